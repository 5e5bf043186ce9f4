"""COMPASS: contrastive multimodal pretraining for autonomous systems.

Public names only; nothing heavy is imported here (torch is imported by the modules that need
it): the weight loaders of :mod:`compass.weights` (``compass.load_encoder``, ...) and
:func:`compass.encode` are imported when first used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from compass.errors import (
    AlignmentError,
    DecodeError,
    ForkError,
    InternalError,
    InvalidDataError,
    LayoutError,
    LoaderConfigError,
    LoaderError,
    LoaderIOError,
    MissingFileError,
    ParseError,
)

if TYPE_CHECKING:
    from compass.inference import InputContract, encode
    from compass.weights import load_encoder, load_finetuned, load_graph, load_into, resolve_checkpoint

__version__ = "0.1.0"

# Public names imported on first use (they load torch): name -> module.
_LAZY = {**dict.fromkeys(("load_encoder", "load_finetuned", "load_graph", "load_into", "resolve_checkpoint"), "weights"),
         **dict.fromkeys(("InputContract", "encode"), "inference")}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"compass.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'compass' has no attribute {name!r}")

__all__ = [
    "AlignmentError",
    "DecodeError",
    "ForkError",
    "InternalError",
    "InvalidDataError",
    "LayoutError",
    "LoaderConfigError",
    "LoaderError",
    "LoaderIOError",
    "MissingFileError",
    "ParseError",
    "InputContract",
    "__version__",
    "encode",
    "load_encoder",
    "load_finetuned",
    "load_graph",
    "load_into",
    "resolve_checkpoint",
]
