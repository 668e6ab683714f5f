"""The documentation stays inside the repository: no project file points at the old contract and
fact files outside it (a user's clone does not have them), every relative link of README.md and
docs/*.md reaches a file (and a heading, when it names one), and README keeps its two commands."""

from __future__ import annotations

import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# What is not the project's own text (the .gitignore's entries): environments, caches and build
# metadata anywhere, run, data and build output at the top; the models' large binary files.
SKIPPED_ANYWHERE = {".git", ".venv", ".venv-bpy42", "__pycache__", ".pytest_cache", ".hypothesis"}
SKIPPED_AT_TOP = {"runs", "data", "out", "build", "dist"}
MAX_TEXT_BYTES = 2 * 1024 * 1024
# The two files that lived beside the repository (in ../shared/) before docs/ held their content;
# spelled in pieces so that this file does not name them itself.
OUTSIDE_DOCS = re.compile(r"\b(?:" + "DESIGN" + "|" + "FACTS" + r")\.md\b")
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)
INLINE_CODE = re.compile(r"`[^`\n]*`")
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.MULTILINE)


def project_text_files(root: Path = ROOT):
    """(path, text) of every UTF-8 text file of the project (binary files and skipped folders left out)."""
    for folder, dirs, files in os.walk(root):
        top = Path(folder) == root
        dirs[:] = sorted(
            d
            for d in dirs
            if d not in SKIPPED_ANYWHERE and not d.endswith(".egg-info") and not (top and d in SKIPPED_AT_TOP)
        )
        for name in sorted(files):
            path = Path(folder) / name
            if not path.is_file() or path.stat().st_size > MAX_TEXT_BYTES:
                continue
            try:
                yield path, path.read_text(encoding="utf-8")
            except UnicodeDecodeError:
                continue  # .npy, .png, ...


def references_outside(text: str) -> list[str]:
    """The lines of `text` that name the contract or fact file outside the repository."""
    return [line.strip() for line in text.splitlines() if OUTSIDE_DOCS.search(line)]


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = INLINE_CODE.sub(lambda m: m.group(0).strip("`"), heading).strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    found: set[str] = set()
    for heading in HEADING.findall(FENCE.sub("", markdown)):
        anchor, n = github_anchor(heading), 1
        candidate = anchor
        while candidate in found:  # repeated headings get -1, -2, ...
            candidate, n = f"{anchor}-{n}", n + 1
        found.add(candidate)
    return found


def broken_links(markdown_file: Path) -> list[str]:
    """The relative links of a markdown file (outside code) whose file or heading does not exist."""
    text = markdown_file.read_text(encoding="utf-8")
    prose = INLINE_CODE.sub("", FENCE.sub("", text))
    broken = []
    for target in LINK.findall(prose):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        linked = markdown_file if not path else (markdown_file.parent / path)
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif anchor and linked.suffix == ".md" and anchor not in anchors(linked.read_text(encoding="utf-8")):
            broken.append(f"{target}: no heading #{anchor} in {linked.name}")
    return broken


def documentation_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_no_project_file_refers_to_the_files_outside_the_repository():
    offenders = {
        str(path.relative_to(ROOT)): references_outside(text)
        for path, text in project_text_files()
        if references_outside(text)
    }
    assert offenders == {}


def test_every_relative_link_of_the_documentation_reaches_a_file():
    files = documentation_files()
    assert len(files) >= 8, [f.name for f in files]  # README and the docs pages it links
    broken = {str(f.relative_to(ROOT)): broken_links(f) for f in files if broken_links(f)}
    assert broken == {}


def test_readme_is_short_and_keeps_its_two_commands():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 200
    commands = re.findall(r"^```\n(.*?)\n```", readme, re.MULTILINE | re.DOTALL)
    assert './lamp "a person walks forward, then waves with the right hand"' in commands, commands
    assert "./run_tests" in commands  # .ci/run runs it: the README's test command


def test_the_checks_catch_what_they_look_for(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "here.md").write_text("# Here\n\n## A `code` heading (two)\n", encoding="utf-8")
    page = tmp_path / "page.md"
    page.write_text(
        "[ok](docs/here.md) [ok](docs/here.md#a-code-heading-two) [web](https://example.org/x)\n"
        "[gone](docs/gone.md) [no heading](docs/here.md#elsewhere) `[in code](nowhere.md)`\n"
        "```\n[in a block](nowhere.md)\n```\n",
        encoding="utf-8",
    )
    assert broken_links(page) == [
        "docs/gone.md: no such file",
        "docs/here.md#elsewhere: no heading #elsewhere in here.md",
    ]
    name = "DESIGN" + ".md"
    assert references_outside(f"see ../shared/{name} section 2\nsee docs/design.md") == [
        f"see ../shared/{name} section 2"
    ]
    (tmp_path / "note.py").write_text(f"# {name}\n", encoding="utf-8")
    assert [p.name for p, text in project_text_files(tmp_path) if references_outside(text)] == ["note.py"]
