"""Every experiment by name (what ``python -m compass.experiments NAME`` runs): the paper's
five comparisons (:mod:`compass.experiments.tables`), the evidence experiments
(:mod:`compass.experiments.evidence`) and the build fingerprint
(:mod:`compass.experiments.fingerprint`)."""

from __future__ import annotations

from collections.abc import Callable

from compass.experiments.evidence import EVIDENCE_EXPERIMENTS
from compass.experiments.fingerprint import fingerprint
from compass.experiments.report import Report
from compass.experiments.tables import PAPER_EXPERIMENTS
from compass.experiments.workspace import Workspace

__all__ = ["EXPERIMENTS"]

EXPERIMENTS: dict[str, Callable[[Workspace], Report]] = {**PAPER_EXPERIMENTS, **EVIDENCE_EXPERIMENTS,
                                                          "fingerprint": fingerprint}
