"""Caption lines of the HumanML3D layout: `caption#word/POS word/POS ...#start#end`.

`start` and `end` are seconds into the clip; `0.0#0.0` means the whole clip. Like HumanML3D's own
loaders, a NaN time is read as 0.0 (so `0.0#nan` is the whole clip). A line whose finite times give an
empty or negative interval is malformed; one whose emptiness comes only from a NaN end is what the
upstream loaders silently drop, so it is marked (`nan_time`) for the reader to skip and count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from training.data.errors import DataError


@dataclass(frozen=True)
class Caption:
    text: str
    tokens: tuple[str, ...]  # "word/POS" strings as written in the file
    start: float  # seconds; start == end == 0.0 means the whole clip
    end: float
    line: int  # 1-based line number in its file
    nan_time: bool = False  # a start or end was NaN in the file (and read as 0.0)

    @property
    def whole_clip(self) -> bool:
        return self.start == 0.0 and self.end == 0.0

    @property
    def words(self) -> tuple[str, ...]:
        return tuple(token.rsplit("/", 1)[0] for token in self.tokens)

    @property
    def pos_tags(self) -> tuple[str, ...]:
        return tuple(token.rsplit("/", 1)[1] for token in self.tokens)

    def frame_range(self, fps: float) -> tuple[int, int]:
        """[first, last) feature frames of a timed caption, truncated to whole frames as HumanML3D does."""
        return int(self.start * fps), int(self.end * fps)


def _parse_time(field: str, name: str, path: Path, line_number: int) -> tuple[float, bool]:
    try:
        value = float(field)
    except ValueError:
        raise DataError(f"{name} time {field!r} is not a number", path, line_number) from None
    if math.isnan(value):
        return 0.0, True
    if math.isinf(value) or value < 0:
        raise DataError(f"{name} time {field!r} must be a finite number of seconds >= 0", path, line_number)
    return value, False


def parse_caption_line(line: str, path: str | Path, line_number: int) -> Caption:
    """One caption line (without its newline); `path` and `line_number` (1-based) name it in errors."""
    path = Path(path)
    stripped = line.strip()
    if not stripped:
        raise DataError("empty caption line", path, line_number)
    fields = stripped.split("#")
    if len(fields) != 4:
        raise DataError(
            f"expected 'caption#tokens#start#end' (4 fields separated by '#'), got {len(fields)} fields",
            path,
            line_number,
        )
    text, token_field, start_field, end_field = fields
    text = text.strip()
    if not text:
        raise DataError("empty caption text", path, line_number)
    tokens = tuple(token_field.split())
    if not tokens:
        raise DataError("no tokens (expected 'word/POS word/POS ...')", path, line_number)
    for token in tokens:
        word, slash, pos = token.rpartition("/")
        if not slash or not word or not pos:
            raise DataError(f"token {token!r} is not of the form word/POS", path, line_number)
    start, start_nan = _parse_time(start_field, "start", path, line_number)
    end, end_nan = _parse_time(end_field, "end", path, line_number)
    nan_time = start_nan or end_nan
    whole = start == 0.0 and end == 0.0
    if not whole and start >= end and not end_nan:
        raise DataError(f"start {start_field} s is not before end {end_field} s", path, line_number)
    return Caption(text=text, tokens=tokens, start=start, end=end, line=line_number, nan_time=nan_time)


def read_captions(path: str | Path) -> list[Caption]:
    """All captions of one `texts/<id>.txt` file, in file order. A file without any caption is an error."""
    path = Path(path)
    try:
        content = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError("caption file is missing", path) from None
    except UnicodeDecodeError as error:
        raise DataError(f"not UTF-8 text ({error.reason} at byte {error.start})", path) from None
    lines = content.splitlines()
    # A file may end with blank lines (editors add them); a blank line between captions is malformed.
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise DataError("caption file has no captions", path)
    return [parse_caption_line(line, path, number) for number, line in enumerate(lines, start=1)]
