"""The one exception the data readers raise for malformed input on disk."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """Malformed data: the message names the file and, where it applies, the 1-based line.

    `file` and `line` are kept as attributes so callers (the CLI, the trainers) can print or test them.
    """

    def __init__(self, message: str, file: str | Path | None = None, line: int | None = None):
        self.reason = message
        self.file = Path(file) if file is not None else None
        self.line = line
        where = ""
        if self.file is not None:
            where = f"{self.file}:{line}: " if line is not None else f"{self.file}: "
        super().__init__(where + message)
