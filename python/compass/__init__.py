"""COMPASS: contrastive multimodal pretraining for autonomous systems.

Public names only; nothing heavy is imported here (torch is imported by the modules that need
it).
"""

from __future__ import annotations

from compass import errors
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

# The errors' names, and the version.
__all__ = [*errors.__all__, "__version__"]
