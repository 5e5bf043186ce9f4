"""Data: the torch-facing wrapper of the native clip loader, and its settings.

The names load lazily, so that ``compass.data.settings`` (and :mod:`compass.config`) can be
imported without loading the native extension.
"""

from __future__ import annotations

import importlib
from typing import Any

from compass.data.settings import LoaderConfig

__all__ = ["LoaderConfig", "TorchClipLoader", "open_dataset", "rgb_to_float"]

_LAZY = {"TorchClipLoader": "compass.data.loader", "open_dataset": "compass.data.loader",
         "rgb_to_float": "compass.utils.images"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
