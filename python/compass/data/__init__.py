"""Data: the torch-facing wrapper of the native clip loader."""

from compass.data.loader import LoaderConfig, TorchClipLoader, open_dataset, rgb_to_float

__all__ = ["LoaderConfig", "TorchClipLoader", "open_dataset", "rgb_to_float"]
