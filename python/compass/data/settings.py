"""The settings of a clip loader, as a frozen dataclass that configs hold and save.

Pure Python: importing it (and :mod:`compass.config`, which holds one) does not load the
native extension. The defaults are the Rust core's (``LoaderConfig::default()``);
tests/loader/test_defaults.py fails when this class, ``ClipLoader``'s keywords or the stub
drift from them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from compass.errors import LoaderConfigError

__all__ = ["LoaderConfig"]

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

    modalities: tuple[str, ...] = ("rgb", "depth", "flow")
    batch_size: int = 8
    num_blocks: int = 4
    block_len: int = 1
    frame_stride: int = 1
    start_step: int = 0
    size: tuple[int, int] = (128, 128)
    shuffle: bool = True
    seed: int = 0
    rank: int = 0
    world_size: int = 1
    drop_last: bool = True
    allow_overlap: bool = False
    hard_negatives: int = 0
    min_gap: int = 0
    anchor: str | None = None
    align: str = "nearest"
    tolerance: float | None = None
    crop_scale: tuple[float, float] = (1.0, 1.0)
    crop_ratio: tuple[float, float] = (0.75, 4 / 3)
    hflip: float = 0.0
    color_jitter: tuple[float, float, float] = (0.0, 0.0, 0.0)
    depth_mode: str = "nearest"
    depth_scale: float = 1.0
    depth_max: float | None = None
    flow_scale: float = 1.0
    check_finite: bool = True
    num_threads: int = 0
    prefetch: int = 2
    on_error: str = "raise"
    cache_bytes: int = 0
    cache_dir: str | None = None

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
