"""COMPASS: contrastive multimodal pretraining for autonomous systems.

Public names only; nothing heavy is imported here (torch is imported by the modules that need
it): the weight loaders of :mod:`compass.weights` (``compass.load_encoder``, ...) are imported
when first used.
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
    from compass.weights import load_encoder, load_finetuned, load_graph, load_into, resolve_checkpoint

__version__ = "0.1.0"

_WEIGHTS = ("load_encoder", "load_finetuned", "load_graph", "load_into", "resolve_checkpoint")


def __getattr__(name: str) -> Any:
    if name in _WEIGHTS:
        from compass import weights

        return getattr(weights, name)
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
    "__version__",
    "load_encoder",
    "load_finetuned",
    "load_graph",
    "load_into",
    "resolve_checkpoint",
]
