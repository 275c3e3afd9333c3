"""Rewrite one section of a markdown page in place, keeping the rest: the benchmark scripts' way of putting
their tables into docs/performance.md."""

from __future__ import annotations

from pathlib import Path


def replace_section(path: str | Path, heading: str, body: str) -> Path:
    """Put ``heading`` (a line such as "## A benchmark cell") followed by ``body`` where that section is, up
    to the next heading of the same level, or at the end of the page if it has no such section yet."""
    path = Path(path)
    text = path.read_text() if path.exists() else ""
    level = heading.split(" ", 1)[0] + " "
    section = f"{heading}\n\n{body.strip()}\n"
    lines = text.splitlines(keepends=True)
    starts = [i for i, line in enumerate(lines) if line.rstrip("\n") == heading]
    if not starts:
        path.write_text(text.rstrip() + ("\n\n" if text.strip() else "") + section)
        return path
    start = starts[0]
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith(level)), len(lines))
    tail = "".join(lines[end:])
    path.write_text("".join(lines[:start]) + section + ("\n" + tail if tail else ""))
    return path
