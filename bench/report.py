"""Write one benchmark's results into its own section of docs/benchmarks.md.

Each benchmark owns the text between ``<!-- bench:NAME -->`` and ``<!-- /bench:NAME -->``;
running it again replaces only that section, so benchmarks never overwrite each other.
"""
from __future__ import annotations

import platform
import re
from datetime import date
from pathlib import Path

import os

DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
_PREAMBLE = (
    "# Benchmarks\n\n"
    "Every figure here was written by a script under bench/ (never by hand, never by a test). "
    "Speed is reported as ratios against a baseline measured in the same run on the same data; "
    "absolute numbers depend on the machine named in each section.\n"
)


def machine_line() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, {date.today().isoformat()}"


def write_section(name: str, markdown: str) -> Path:
    """Replace (or append) the section ``name`` of docs/benchmarks.md with ``markdown``."""
    DOC.parent.mkdir(parents=True, exist_ok=True)
    text = DOC.read_text() if DOC.exists() else _PREAMBLE
    block = f"<!-- bench:{name} -->\n{markdown.strip()}\n<!-- /bench:{name} -->"
    pattern = re.compile(rf"<!-- bench:{re.escape(name)} -->.*?<!-- /bench:{re.escape(name)} -->", re.S)
    text = pattern.sub(lambda _m: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    DOC.write_text(text)
    return DOC


def publish(name: str, markdown: str, write: bool) -> str:
    """Print a bench's ``markdown`` and, when ``write``, make it section ``name`` of docs/benchmarks.md."""
    print(markdown)
    if write:
        write_section(name, markdown)
    return markdown
