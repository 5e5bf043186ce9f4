"""The exceptions of compass.

Pure Python, so that each class can also be a built-in one: ``except FileNotFoundError``
catches a missing frame, ``except ValueError`` a corrupt one. The native loader
(``compass._loader``) raises these; every message names the file and the reason.
"""

from __future__ import annotations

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
]


class LoaderError(Exception):
    """Base class of every error the data loader raises."""


class MissingFileError(LoaderError, FileNotFoundError):
    """A dataset root, a frame or a side file (poses, calibration) does not exist."""


class LoaderIOError(LoaderError, OSError):
    """A file exists but cannot be read (permissions, I/O error)."""


class DecodeError(LoaderError, ValueError):
    """A file's bytes are not a valid PNG, JPEG or ``.npy`` (truncated, corrupt)."""


class InvalidDataError(LoaderError, ValueError):
    """A file decodes but holds the wrong dtype, shape or values (NaN, inf) for its stream."""


class ParseError(LoaderError, ValueError):
    """A text file of the dataset (poses, times, calibration, manifest) cannot be parsed."""


class LayoutError(LoaderError, ValueError):
    """The dataset's layout is inconsistent: streams whose frame counts disagree, no layout."""


class AlignmentError(LoaderError, ValueError):
    """Streams cannot be aligned as asked (a stream is missing, nothing survives)."""


class LoaderConfigError(LoaderError, ValueError):
    """An argument of the loader is out of range or inconsistent with the dataset."""


class ForkError(LoaderError, RuntimeError):
    """A loader was used in a process forked after it was created."""


class InternalError(LoaderError, RuntimeError):
    """A failure that is not the input's fault (a panic inside the loader): a bug to report; the
    message names the files that were being read."""
