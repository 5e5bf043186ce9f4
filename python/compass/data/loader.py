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
metadata. The README's table "A batch" is the one description of every key, dtype and shape (a
test holds real batches to it).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from compass import _loader
from compass.errors import LoaderConfigError
from compass.utils.images import IMAGENET_MEAN, IMAGENET_STD, rgb_to_float

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "LoaderConfig", "TorchClipLoader", "open_dataset", "rgb_to_float"]

# The defaults are the Rust core's (``LoaderConfig::default()``), read once from the extension,
# so that this class, ``ClipLoader``'s keywords and the stub cannot drift apart
# (tests/loader/test_defaults.py holds the other two to them).
_RUST: dict[str, Any] = _loader.loader_defaults()


@dataclass(frozen=True)
class LoaderConfig:
    """Settings of a :class:`TorchClipLoader`; the fields are ``ClipLoader``'s arguments, and
    their defaults are the native loader's.

    Attributes:
        modalities: Streams to return (``rgb``, ``depth``, ``flow``, ``flow_mask``, ``seg``,
            ``rgb_right``, ..., ``gray`` for KITTI).
        batch_size: Clips per batch (B).
        num_blocks: Time steps per clip (N).
        block_len: Frames per time step (SL).
        frame_stride: Anchor frames between consecutive frames of a clip.
        start_step: Frames between candidate clip starts; 0 tiles clips without overlap.
        size: Output (height, width).
        shuffle: Shuffle clips each epoch (seeded by ``seed`` and the epoch).
        seed: Seed of shuffling, augmentation and negatives.
        rank: This process's rank; clips are sharded without overlap.
        world_size: Number of ranks.
        drop_last: Drop a last, smaller batch.
        allow_overlap: Allow clips that overlap in time in one batch (``same_moment`` marks them).
        hard_negatives: K hard negatives per clip: clips of the same trajectory far away in time.
        min_gap: Frames that must separate a hard negative from its clip.
        anchor: Stream whose clock clips follow (None: ``rgb`` if requested, else the first).
        align: ``nearest``, ``exact`` or ``previous`` (for streams at a lower rate).
        tolerance: Alignment tolerance in seconds (None: the policy's default).
        crop_scale: Random crop area range; (1, 1) disables crops.
        crop_ratio: Random crop aspect-ratio range.
        hflip: Probability of a horizontal flip per clip (flow u is negated).
        color_jitter: Brightness, contrast, saturation strengths for RGB.
        depth_mode: ``nearest`` or ``min`` (nearest surface in the footprint).
        depth_scale: Multiplier of depth values.
        depth_max: Clamp of depth values (metres) before scaling; None keeps the sky at 10000.
        flow_scale: Multiplier of flow vectors (0.05 gives PWC-Net's scale).
        check_finite: Refuse depth and flow with NaN or inf.
        num_threads: Worker threads (0: every available core).
        prefetch: Batches decoded ahead.
        on_error: ``raise`` or ``skip`` (leave a broken clip out and count it).
        cache_bytes: Budget of the decoded-frame cache in bytes (0: off).
        cache_dir: Keep the cache in a memory-mapped file in this folder (None: in memory).
    """

    modalities: tuple[str, ...] = tuple(_RUST["modalities"])
    batch_size: int = _RUST["batch_size"]
    num_blocks: int = _RUST["num_blocks"]
    block_len: int = _RUST["block_len"]
    frame_stride: int = _RUST["frame_stride"]
    start_step: int = _RUST["start_step"]
    size: tuple[int, int] = _RUST["size"]
    shuffle: bool = _RUST["shuffle"]
    seed: int = _RUST["seed"]
    rank: int = _RUST["rank"]
    world_size: int = _RUST["world_size"]
    drop_last: bool = _RUST["drop_last"]
    allow_overlap: bool = _RUST["allow_overlap"]
    hard_negatives: int = _RUST["hard_negatives"]
    min_gap: int = _RUST["min_gap"]
    anchor: str | None = _RUST["anchor"]
    align: str = _RUST["align"]
    tolerance: float | None = _RUST["tolerance"]
    crop_scale: tuple[float, float] = _RUST["crop_scale"]
    crop_ratio: tuple[float, float] = _RUST["crop_ratio"]
    hflip: float = _RUST["hflip"]
    color_jitter: tuple[float, float, float] = _RUST["color_jitter"]
    depth_mode: str = _RUST["depth_mode"]
    depth_scale: float = _RUST["depth_scale"]
    depth_max: float | None = _RUST["depth_max"]
    flow_scale: float = _RUST["flow_scale"]
    check_finite: bool = _RUST["check_finite"]
    num_threads: int = _RUST["num_threads"]
    prefetch: int = _RUST["prefetch"]
    on_error: str = _RUST["on_error"]
    cache_bytes: int = _RUST["cache_bytes"]
    cache_dir: str | None = _RUST["cache_dir"]

    def __post_init__(self) -> None:
        """Checks every value as the native loader will, so that a bad one fails here, at
        construction, with the field's name (not later, or as a bare ``OverflowError``)."""
        for name in ("batch_size", "num_blocks", "block_len", "frame_stride", "world_size"):
            _require(name, getattr(self, name), lambda v: isinstance(v, int) and v >= 1, "an integer >= 1")
        for name in ("start_step", "seed", "rank", "hard_negatives", "min_gap", "num_threads", "prefetch", "cache_bytes"):
            _require(name, getattr(self, name), lambda v: isinstance(v, int) and v >= 0, "an integer >= 0")
        _require("rank", self.rank, lambda v: v < self.world_size, f"below world_size ({self.world_size})")
        _require("size", self.size, lambda v: len(v) == 2 and all(isinstance(x, int) and x >= 1 for x in v),
                 "(height, width), positive integers")
        _require("modalities", self.modalities, lambda v: len(v) >= 1, "at least one stream")
        _require("crop_scale", self.crop_scale, lambda v: 0 < v[0] <= v[1] <= 1, "0 < min <= max <= 1")
        _require("crop_ratio", self.crop_ratio, lambda v: 0 < v[0] <= v[1] and math.isfinite(v[1]), "0 < min <= max")
        _require("hflip", self.hflip, lambda v: 0 <= v <= 1, "a probability in [0, 1]")
        _require("color_jitter", self.color_jitter, lambda v: len(v) == 3 and all(0 <= x <= 1 for x in v),
                 "three strengths in [0, 1]")
        _require("depth_scale", self.depth_scale, lambda v: math.isfinite(v) and v > 0, "finite and positive")
        _require("flow_scale", self.flow_scale, lambda v: math.isfinite(v) and v != 0, "finite and non-zero")
        _require("depth_max", self.depth_max, lambda v: v is None or (math.isfinite(v) and v > 0), "None, or finite and positive")
        _require("tolerance", self.tolerance, lambda v: v is None or (math.isfinite(v) and v >= 0), "None, or finite and >= 0 seconds")
        for name, allowed in (("align", ("nearest", "exact", "previous")), ("depth_mode", ("nearest", "min")),
                              ("on_error", ("raise", "skip"))):
            _require(name, getattr(self, name), lambda v: v in allowed, " or ".join(allowed))

    def kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``compass._loader.ClipLoader`` (without ``modalities``)."""
        out = dataclasses.asdict(self)
        out.pop("modalities")
        return out


def _require(name: str, value: Any, ok: Callable[[Any], bool], what: str) -> None:
    try:
        good = ok(value)
    except (TypeError, ValueError, IndexError):
        good = False
    if not good:
        raise LoaderConfigError(f"invalid argument: {name} must be {what}, got {value!r}")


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
        self._loader = _loader.ClipLoader(
            self.dataset, list(self.config.modalities), **self.config.kwargs()
        )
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
