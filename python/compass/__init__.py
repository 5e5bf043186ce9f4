"""COMPASS: contrastive multimodal pretraining for autonomous systems.

Public names only; nothing heavy is imported here (torch is imported by the modules that need
it).
"""

from __future__ import annotations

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

__version__ = "0.1.0"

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
]
