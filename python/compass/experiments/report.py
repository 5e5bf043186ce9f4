"""What an experiment returns: its report (markdown sections, figures, per-run rows), which
``python -m compass.experiments`` writes as NAME.md, NAME.csv and the figures."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Report"]


@dataclass
class Report:
    """What an experiment found: markdown sections and figures (written by the caller)."""

    title: str
    sections: list[str] = field(default_factory=list)
    figures: dict[str, Callable[[Path], None]] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)  # per-seed results, written as NAME.csv

    def table(self, header: list[str], rows: list[list[str]], caption: str = "") -> None:
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        self.sections.append((caption + "\n\n" if caption else "") + "\n".join(lines))
