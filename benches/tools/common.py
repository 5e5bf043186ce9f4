"""What the investigation tools share: the loader benchmark's module (its data set, its
configurations, its timing helpers), imported from the benchmark suite one folder up."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

BENCHES = Path(__file__).resolve().parents[1]


def loader_benchmark() -> ModuleType:
    """``benches/loader_vs_torch.py`` as a module."""
    if str(BENCHES) not in sys.path:
        sys.path.insert(0, str(BENCHES))
    return importlib.import_module("loader_vs_torch")
