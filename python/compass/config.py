"""Frozen dataclass configs of a pretraining run, saved as ``config.json`` beside checkpoints."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from compass.data.settings import PRETRAIN_LOADER, PRETRAIN_SIZES, LoaderConfig
from compass.utils.files import write_json_atomic
from compass.utils.cli import int_list, name_list, nonneg_int, positive_float, positive_int, weights
from compass.utils.settings import RunSettings, setting

__all__ = ["DataConfig", "OptimConfig", "PRESET_CONFIGS", "PRETRAIN_LOADER", "PretrainConfig"]



# Names of the first release's flat DataConfig fields that are not LoaderConfig's.
_OLD_NAMES = {"threads": "num_threads"}


@dataclass(frozen=True)
class DataConfig:
    """What the loader feeds: the dataset and the loader's settings."""

    root: str | None = setting(None, flag="--data", convert=str,
                               help="dataset root (TartanAir, KITTI or a manifest); default: the built-in world")
    loader: LoaderConfig = PRETRAIN_LOADER

    @staticmethod
    def from_dict(d: dict[str, Any]) -> DataConfig:
        """Reads ``config.json``'s ``data``; the first release's flat fields (``size``,
        ``threads``, ...) are read into the loader settings."""
        values = dict(d.get("loader", {}))
        values |= {_OLD_NAMES.get(k, k): v for k, v in d.items() if k not in ("root", "loader")}
        return DataConfig(root=d.get("root"), loader=LoaderConfig.from_dict(values, PRETRAIN_LOADER))



EPOCH_UNITS = ("clips", "trajectories")
# Where a run computes in bfloat16 (compass.training.Precision), and the 3-D convolutions' memory format.
PRECISIONS = ("auto", "fp32", "bf16")
LAYOUTS = ("auto", "channels-last", "contiguous")


@dataclass(frozen=True)
class OptimConfig:
    """Adam, as DPC/MemDPC, and the schedule of a run.

    Attributes:
        lr: Adam's learning rate.
        weight_decay: Adam's weight decay.
        epochs: Epochs, in ``epoch_unit``.
        max_steps: A cap on the steps (None: the epochs decide).
        epoch_unit: What one epoch is: ``clips`` (every clip of every trajectory, as the loader
            tiles them) or ``trajectories`` (one clip per trajectory, as MemDPC counts an epoch:
            its data set draws one random clip of each video).
        lr_milestones: Epochs (in ``epoch_unit``) after which the learning rate is multiplied by
            ``lr_gamma``, as MemDPC's step decay.
        lr_gamma: The factor of each decay.
    """

    lr: float = setting(1e-3, flag="--lr", type=positive_float, help="Adam learning rate (default 1e-3)")
    weight_decay: float = 1e-5
    epochs: int = setting(4, flag="--epochs", type=positive_int, is_runtime=True, help="epochs (overrides the preset config)")
    max_steps: int | None = setting(None, flag="--max-steps", type=positive_int, is_runtime=True,
                                    help="train this many optimiser steps in all (a rerun with a larger value continues to it); "
                                    "with --epochs too, whichever ends first")
    epoch_unit: str = setting("clips", flag="--epoch-unit", choices=EPOCH_UNITS,
                              help="what an epoch is: clips (every clip of every trajectory; the cpu scale) or trajectories "
                              "(one clip per trajectory, as MemDPC counts epochs; the paper scale); the step count is printed "
                              "at the start")
    lr_milestones: tuple[int, ...] = setting((), flag="--lr-milestones", type=int_list,
                                             help="epochs after which the learning rate is multiplied by 0.1, comma-separated "
                                             "(the paper scale: 300,400, MemDPC's step decay; empty: none)")
    lr_gamma: float = 0.1

    def __post_init__(self) -> None:
        if self.epoch_unit not in EPOCH_UNITS:
            raise ValueError(f"epoch_unit must be one of {', '.join(EPOCH_UNITS)}, got {self.epoch_unit!r}")
        if list(self.lr_milestones) != sorted(set(self.lr_milestones)) or any(m < 1 for m in self.lr_milestones):
            raise ValueError(f"lr_milestones must be increasing epochs >= 1, got {list(self.lr_milestones)}")
        if not 0 < self.lr_gamma <= 1:
            raise ValueError(f"lr_gamma must be in (0, 1], got {self.lr_gamma}")

    @staticmethod
    def from_dict(d: dict[str, Any]) -> OptimConfig:
        values: dict[str, Any] = {k: tuple(v) if k == "lr_milestones" else v for k, v in d.items()}
        return OptimConfig(**values)


@dataclass(frozen=True)
class PretrainConfig(RunSettings):
    """A whole run. `spatial`, `temporal`, `objectives`, `loss_weights`, `graph_variant` and
    `graph_options` override the preset's graph (``compass.models.graph.GRAPH_VARIANTS`` and
    ``GRAPH_OPTIONS``); `objectives` names the losses trained (``m``, ``s``, ``sm``, ...)."""

    preset: str = "compass"
    graph_variant: str = "paper"
    graph_options: dict[str, str] | None = None
    width: float = setting(0.25, flag="--width", type=positive_float, help="encoder width multiplier (1.0 is the paper's network)")
    spatial: tuple[str, ...] | None = setting(
        None, flag="--spatial", type=name_list,
        help="spatial modalities, comma-separated (the preset's by default; compass: rgb,depth; add seg for segmentation)")
    temporal: tuple[str, ...] | None = setting(None, flag="--temporal", type=name_list,
                                               help="temporal modalities, comma-separated (compass: flow)")
    objectives: tuple[str, ...] | None = setting(
        None, flag="--objectives", type=name_list,
        help="the objectives trained, comma-separated: m (L_m, temporal: each spatial modality predicts the next flow step), "
        "s (L_s, spatial: the spatial modalities of one moment agree), sm (L_sm, spatio-temporal: the future across "
        "modalities), sm_intra, instance (the baselines'); default the preset's (compass: m,s,sm). Refused at the start "
        "when one cannot be formed from the modalities (m needs --temporal, s two spatial modalities) or none would train")
    loss_weights: dict[str, float] | None = setting(None, flag="--loss-weights", type=weights,
                                                    help="objective weights, e.g. m=1,s=0.5,sm=1 (default all 1: L = L_m + L_s + L_sm)")
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    # seed, device, amp (False: float32 on CUDA too, as precision "fp32") and keep_last: RunSettings'.
    precision: str = setting("auto", flag="--precision", choices=PRECISIONS, is_runtime=True,
                             help="auto (default): bfloat16 autocast on CUDA and on CPUs with AMX or AVX-512 BF16 (where it is "
                             "faster), float32 on other CPUs; fp32: never; bf16: always")
    compile: bool = setting(False, flag="--compile", switch=True, is_runtime=True,
                            help="torch.compile the model (slow first step, faster after)")
    compile_backend: str = setting("inductor", flag="--compile-backend", choices=("inductor", "aot_eager", "eager"), is_runtime=True,
                                   help="torch.compile's backend: inductor (generated kernels; a CPU's first step takes "
                                   "minutes) or aot_eager (traced only: checks the graph compiles, quickly)")
    layout: str = setting("auto", flag="--layout", choices=LAYOUTS, is_runtime=True,
                          help="memory format of the 3-D convolutions: auto (default: channels-last on the CPU, where oneDNN "
                          "is faster with it; the default on CUDA), channels-last (on any device), contiguous")
    save_every: int = setting(0, flag="--save-every", type=nonneg_int, is_runtime=True,
                              help="steps between checkpoints (default: every epoch)")
    init: str | None = setting(None, flag="--init",
                               help="start from these weights (a checkpoint file or a run folder: its newest checkpoint) "
                               "instead of a random initialisation; a fresh run, not a resume")
    probe_every: int = setting(100, flag="--probe-every", type=nonneg_int, is_runtime=True,
                               help="steps between downstream probes: a ridge head on frozen features, steering and depth "
                               "layout (RGB) and ego-motion (flow), logged as probe_* in metrics.csv, TensorBoard and "
                               "loss_curves.png (default 100; 0: off)")

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    def save(self, path: Path, graph: dict[str, Any] | None = None) -> None:
        """Writes the run's settings (and, if given, the resolved graph as ``graph``) atomically."""

        write_json_atomic(path, {**asdict(self), **({"graph": graph} if graph is not None else {})})

    @staticmethod
    def from_dict(d: dict[str, Any]) -> PretrainConfig:
        data = DataConfig.from_dict(d.get("data", {}))
        optim = OptimConfig.from_dict(d.get("optim", {}))
        rest: dict[str, Any] = {k: tuple(v) if k in ("spatial", "temporal", "objectives") and v is not None else v
                                for k, v in d.items() if k not in ("data", "optim", "graph")}
        # Runs before `precision` existed asked for bfloat16 on any CPU with `amp_cpu` (it
        # yielded to `amp` off).
        if rest.pop("amp_cpu", False) and rest.get("amp", True) and rest.get("precision", "auto") == "auto":
            rest["precision"] = "bf16"
        return PretrainConfig(data=data, optim=optim, **rest)


# `--scale`: the CPU default, and the authors' settings for GPUs (docs/reference.md, section 4).
PRESET_CONFIGS = {
    "cpu": PretrainConfig(),
    "paper": PretrainConfig(
        width=1.0,
        data=DataConfig(loader=replace(PRETRAIN_LOADER, size=PRETRAIN_SIZES["paper"], num_blocks=4, batch_size=16, cache_bytes=0)),
        # 600 epochs as the authors' checkpoint name says, in MemDPC's unit (one clip per video),
        # with MemDPC's step decay (x0.1 after epochs 300 and 400, its UCF101 schedule; the
        # COMPASS authors' own decay is not released).
        optim=OptimConfig(lr=1e-3, weight_decay=1e-5, epochs=600, epoch_unit="trajectories", lr_milestones=(300, 400)),
    ),
}
