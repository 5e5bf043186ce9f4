"""docs/layout.md names every source file: each `.rs` under rust/src and each `.py` under
python/compass appears in its tables, by name, through a `{a,b}` group, or under a folder the
table names with a trailing slash."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _named(section: str) -> set[str]:
    names: set[str] = set()
    for token in re.findall(r"`([^`\s]+)`", section):
        group = re.fullmatch(r"(.*)\{([^}]*)\}(.*)", token)
        names.update(f"{group[1]}{part}{group[3]}" for part in group[2].split(",")) if group else names.add(token)
    return names


def _missing(section: str, base: Path, pattern: str) -> list[str]:
    named = _named(section)
    folders = tuple(n for n in named if n.endswith("/"))
    files = (p.relative_to(base).as_posix() for p in sorted(base.rglob(pattern)))
    return [f for f in files if f not in named and not f.startswith(folders) and "__pycache__" not in f]


def test_layout_names_every_rust_and_python_file() -> None:
    text = (ROOT / "docs/layout.md").read_text()
    rust, python = text.split("## The Python package")
    assert _missing(rust, ROOT / "rust/src", "*.rs") == []
    assert _missing(python.split("## Command lines")[0], ROOT / "python/compass", "*.py") == []
