"""The paper's comparisons rebuilt on the built-in world (``python -m compass.experiments NAME``):
``steering-table`` (Table I), ``rgb-ablation`` (multimodal against RGB-only pretraining),
``drone-efficiency`` (data efficiency) and ``vo`` (Table II), each at a ``quick``, ``full`` or
``gpu`` scale (``compass.experiments.settings``); the evidence experiments; every one by name in
``compass.experiments.registry.EXPERIMENTS`` (not imported here: it imports every experiment)."""

from compass.experiments.report import Report
from compass.experiments.settings import SCALES, Scale
from compass.experiments.workspace import Workspace

__all__ = ["Report", "SCALES", "Scale", "Workspace"]
