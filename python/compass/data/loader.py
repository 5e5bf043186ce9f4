"""Batches of multimodal clips as torch tensors, from the native loader ``compass._loader``.

``TorchClipLoader`` replaces a ``torch.utils.data.DataLoader`` and its worker processes: the
Rust loader decodes, resizes and aligns frames in its own threads with the GIL released, and
each batch reaches torch without a copy (``torch.from_numpy`` on arrays that own Rust's
buffers). Use it in the training process itself; there is nothing to fork.

Example:
    >>> from compass.data import LoaderConfig, TorchClipLoader
    >>> loader = TorchClipLoader("data/tartanair", LoaderConfig(batch_size=8))  # doctest: +SKIP
    >>> for batch in loader:  # doctest: +SKIP
    ...     rgb = batch["rgb"]      # uint8 (B, N, 3, SL, H, W)
    ...     flow = batch["flow"]    # float32 (B, N, 2, SL, H, W)

A batch is a dict: per modality a tensor ``[B, N, C, SL, H, W]`` (B clips, N time steps, C
channels, SL frames per step; RGB uint8, normalise it with :func:`rgb_to_float`), and the clips'
metadata. The table "A batch" of docs/loader.md is the one description of every key, dtype and shape (a
test holds real batches to it).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch

from compass import _loader
from compass.data.settings import LoaderConfig
from compass.utils.images import IMAGENET_MEAN, IMAGENET_STD, rgb_to_float

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "LoaderConfig", "TorchClipLoader", "open_dataset", "rgb_to_float"]

def open_dataset(
    root: str | os.PathLike[str],
    *,
    layout: str | None = None,
    envs: Sequence[str] | None = None,
    difficulties: Sequence[str] | None = None,
    trajectories: Sequence[str] | None = None,
    modalities: Sequence[str] | None = None,
    rate: float = 10.0,
    exclude: Sequence[str] | None = None,
    on_error: str = "raise",
) -> _loader.Dataset:
    """Indexes a dataset (TartanAir, KITTI odometry or a manifest); see ``compass._loader.Dataset``.
    ``on_error="skip"`` leaves out trajectories that cannot be indexed (``Dataset.skipped`` says
    why); ``exclude`` leaves out named ones (e.g. those ``python -m compass.data.verify`` reported)."""
    def as_list(values: Sequence[str] | None) -> list[str] | None:
        return None if values is None else list(values)

    return _loader.Dataset(
        root,
        layout=layout,
        envs=as_list(envs),
        difficulties=as_list(difficulties),
        trajectories=as_list(trajectories),
        modalities=as_list(modalities),
        rate=rate,
        exclude=as_list(exclude),
        on_error=on_error,
    )


def _to_torch(batch: dict[str, Any], device: torch.device | None, pin: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in batch.items():
        if isinstance(value, np.ndarray):
            tensor = torch.from_numpy(value)  # shares the buffer Rust filled: no copy
            if pin:
                tensor = tensor.pin_memory()
            if device is not None:
                tensor = tensor.to(device, non_blocking=pin)
            out[name] = tensor
        else:
            out[name] = value
    return out


class TorchClipLoader:
    """An iterable of batches of torch tensors; one pass is one epoch.

    Args:
        dataset: A dataset root (indexed with every stream) or an indexed ``Dataset``.
        config: The loader settings.
        device: Move tensors there (None keeps them on the CPU, zero-copy).
        pin_memory: Pin host memory before a CUDA transfer.

    Raises:
        compass.LoaderError: Subclasses name the file and the reason for bad input.
    """

    def __init__(
        self,
        dataset: str | os.PathLike[str] | _loader.Dataset,
        config: LoaderConfig | None = None,
        *,
        device: str | torch.device | None = None,
        pin_memory: bool = False,
    ) -> None:
        self.config = config or LoaderConfig()
        self.dataset = (dataset if isinstance(dataset, _loader.Dataset)
                        else open_dataset(dataset, on_error=self.config.on_error))
        self._loader = _loader.ClipLoader(self.dataset, self.config.settings())
        self.device = torch.device(device) if device is not None else None
        self.pin_memory = pin_memory and torch.cuda.is_available()

    def __len__(self) -> int:
        return len(self._loader)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for batch in self._loader:
            yield _to_torch(batch, self.device, self.pin_memory)

    @property
    def epoch(self) -> int:
        """The epoch of the next batch."""
        return self._loader.epoch

    @property
    def num_clips(self) -> int:
        """Clips per epoch over all ranks."""
        return self._loader.num_clips

    def state_dict(self) -> dict[str, int]:
        """The position of the next batch, for a checkpoint."""
        return self._loader.state_dict()

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Continues exactly where ``state_dict()`` was taken."""
        self._loader.load_state_dict(state)

    def set_epoch(self, epoch: int) -> None:
        """Starts ``epoch`` from its first batch."""
        self._loader.set_epoch(epoch)

    def stats(self) -> dict[str, Any]:
        """Counters: batches, clips, skipped clips by reason, cache hits."""
        return self._loader.stats()

    def close(self) -> None:
        """Stops the worker thread and drops prefetched batches."""
        self._loader.close()
