"""The settings of a clip loader, as a frozen dataclass that configs hold and save.

Pure Python: importing it (and :mod:`compass.config`, which holds one) does not load the
native extension. The names and defaults are the Rust core's table of settings
(``compass._loader.loader_defaults()``), and so are the checks (:meth:`LoaderConfig.check`, and
``ClipLoader`` itself); tests/loader/test_defaults.py fails when this class drifts from them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from compass.utils.cli import image_size, nonneg_int, positive_int
from compass.utils.settings import runtime, setting

__all__ = ["PRETRAIN_LOADER", "PRETRAIN_SIZES", "LoaderConfig"]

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
        flow_source: Where ``flow`` and ``flow_mask`` come from: ``auto`` (the flow files where a
            trajectory has them, else derived in the worker threads from its depth, poses and
            intrinsics, as TartanAir derives its own flow for static scenes), ``files`` (files
            only) or ``depth_pose`` (always derived).
        prepared_dir: Keep decoded frames, resized to the training resolution, in this folder
            between runs (None: off): a second run on the same data, and every epoch after the
            first, reads small files instead of decoding (augmentation still varies per epoch).
            Keyed by each source file's path, size and modification time and the resize
            settings; a changed source or a damaged entry is decoded again; safe for several
            runs at once. ``python -m compass.data.prepare`` fills it ahead of a run.
        prepared_bytes: Bytes the prepared folder may hold; no entry is written beyond it.
    """

    modalities: tuple[str, ...] = runtime(("rgb", "depth", "flow"))
    batch_size: int = setting(8, flag="--batch-size", type=positive_int, help="clips per batch per process")
    num_blocks: int = setting(4, flag="--blocks", type=positive_int, help="time steps per clip (N; one is predicted)")
    block_len: int = 1
    frame_stride: int = 1
    start_step: int = setting(
        0, flag="--start-step", type=nonneg_int,
        help="frames between clip starts: 0 (default) tiles each trajectory with clips that do not overlap; 1 starts a clip at "
        "every frame, for small data (a 189-frame trajectory gives 40 clips an epoch tiled, nearly one a frame so); batches "
        "still keep clips of the same moment apart")
    size: tuple[int, int] = setting((128, 128), flag="--size", type=image_size,
                                    help="input WIDTHxHEIGHT, e.g. 128x128 (more pixels: slower, better features; default 64x64)")
    shuffle: bool = True
    seed: int = 0
    rank: int = runtime(0)
    world_size: int = runtime(1)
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
    num_threads: int = setting(0, flag="--threads", type=nonneg_int, help="loader threads (default: every core)", is_runtime=True)
    prefetch: int = runtime(2)
    on_error: str = setting("raise", flag="--on-error", choices=("raise", "skip"), is_runtime=True,
                            help="a damaged trajectory or a broken frame: raise (stop with the file named; default) or skip "
                            "(leave it out, count it in the log; python -m compass.data.verify finds them before a long run)")
    cache_bytes: int = setting(0, flag="--cache-mb", type=nonneg_int, convert=lambda mb: mb << 20, is_runtime=True,
                               help="decoded-frame cache in MB (0: off); epochs after the first skip decoding")
    cache_dir: str | None = runtime(None)
    flow_source: str = setting(
        "auto", flag="--flow-source", choices=("auto", "files", "depth_pose"),
        help="where flow comes from: auto (default: the flow files where a trajectory has them, else derived from its depth "
        "and poses as TartanAir derives its own), files, or depth_pose (always derived); python -m compass.data.flow writes "
        "flow files once instead")
    prepared_dir: str | None = setting(
        None, flag="--prepared-dir", convert=lambda path: str(Path(path).resolve()), is_runtime=True,
        help="keep decoded frames at the training resolution in this folder between runs (off by default): later runs on the "
        "same data, and later epochs, read them instead of decoding. The run fills it with its own settings and prints at "
        "its end how many frames it found there; python -m compass.data.prepare ROOT --out DIR fills it ahead of a run with "
        "a default run's settings")
    prepared_bytes: int = runtime(16 << 30)

    @classmethod
    def from_dict(cls, values: dict[str, Any], base: LoaderConfig | None = None) -> LoaderConfig:
        """`base` (default: the loader's defaults) with `values` as ``config.json`` holds them
        (JSON lists for the tuple settings)."""
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return dataclasses.replace(base or cls(), **fields)

    def settings(self) -> dict[str, Any]:
        """The settings as ``compass._loader.ClipLoader`` takes them: one mapping by name."""
        return dataclasses.asdict(self)

    def check(self) -> LoaderConfig:
        """Checks every value as the native loader will, before any data is read, and returns
        the settings. The checks are the Rust core's (this class holds no second copy of them).

        Raises:
            compass.LoaderConfigError: naming the setting and what it must be.
        """
        from compass import _loader  # here, so that importing the settings leaves the extension unloaded

        _loader.check_settings(self.settings())
        return self


# The input size of pretraining at each `--scale` (compass.config.PRESET_CONFIGS).
PRETRAIN_SIZES = {"cpu": (64, 64), "paper": (128, 128)}

# The loader settings of pretraining where they differ from the loader's own defaults: a
# CPU-sized input, the augmentations of DPC/MemDPC's recipe (flips, crops, colour jitter),
# depth and flow scaled to about unit range, a decoded-frame cache so that epochs after the
# first skip decoding. Modalities, seed, rank and world size are set by the run (the graph's
# modalities, the run's seed, torchrun's rank). Here, below the presets (compass.config), so that
# compass.data.prepare fills a prepared cache with the settings a default run reads it with.
PRETRAIN_LOADER = LoaderConfig(size=PRETRAIN_SIZES["cpu"], prefetch=3, cache_bytes=2 << 30, hflip=0.5,
                               crop_scale=(0.6, 1.0), color_jitter=(0.3, 0.3, 0.3), depth_max=100.0, depth_scale=0.1,
                               flow_scale=0.1)
