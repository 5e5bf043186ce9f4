"""What the investigation tools share: the loader benchmark's module (its data set, its
configurations, its timing helpers), imported from the benchmark suite one folder up."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from types import ModuleType

BENCHES = Path(__file__).resolve().parents[1]
# Where `benches/loader_vs_torch.py` writes its data set (relative to the repository root).
DATA = Path("bench-data/loader_vs_torch")


def add_data_flag(parser: argparse.ArgumentParser) -> None:
    """``--data``: the loader benchmark's data set, which every tool reads."""
    parser.add_argument("--data", type=Path, default=DATA, help="the loader benchmark's data")


def loader_benchmark() -> ModuleType:
    """``benches/loader_vs_torch.py`` as a module."""
    if str(BENCHES) not in sys.path:
        sys.path.insert(0, str(BENCHES))
    return importlib.import_module("loader_vs_torch")
