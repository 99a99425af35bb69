"""The README's generated blocks: a table that a command writes between two HTML comments, never a hand copy."""

from __future__ import annotations

from pathlib import Path


def markers(name: str) -> tuple[str, str]:
    """The comments that open and close the block ``name``."""
    return f"<!-- {name}: begin -->", f"<!-- {name}: end -->"


def replace_block(readme: Path, name: str, lines: list[str]) -> None:
    """Replace the block ``name`` of ``readme`` (between its :func:`markers`) with ``lines``; nothing if there is no
    README (a copy of the package without it), a ``ValueError`` if it has no such block."""
    if not readme.is_file():
        return
    text = readme.read_text()
    begin, end = markers(name)
    if begin not in text or end not in text:
        raise ValueError(f"{readme} has no {begin} ... {end} block.")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    readme.write_text(head + "\n".join([begin, *lines, end]) + tail)
