"""Frozen dataclass configs of a pretraining run, saved as ``config.json`` beside checkpoints."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from compass.data.settings import PRETRAIN_LOADER, PRETRAIN_SIZES, LoaderConfig
from compass.utils.files import write_json_atomic
from compass.utils.settings import RunSettings, runtime

__all__ = ["DataConfig", "OptimConfig", "PRESET_CONFIGS", "PRETRAIN_LOADER", "PretrainConfig"]



# Names of the first release's flat DataConfig fields that are not LoaderConfig's.
_OLD_NAMES = {"threads": "num_threads"}


@dataclass(frozen=True)
class DataConfig:
    """What the loader feeds: the dataset and the loader's settings."""

    root: str | None = None  # None: the built-in default set (compass.synth.default_dataset)
    loader: LoaderConfig = PRETRAIN_LOADER

    @staticmethod
    def from_dict(d: dict[str, Any]) -> DataConfig:
        """Reads ``config.json``'s ``data``; the first release's flat fields (``size``,
        ``threads``, ...) are read into the loader settings."""
        values = dict(d.get("loader", {}))
        values |= {_OLD_NAMES.get(k, k): v for k, v in d.items() if k not in ("root", "loader")}
        return DataConfig(root=d.get("root"), loader=LoaderConfig.from_dict(values, PRETRAIN_LOADER))


EPOCH_UNITS = ("clips", "trajectories")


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

    lr: float = 1e-3
    weight_decay: float = 1e-5
    epochs: int = runtime(4)
    max_steps: int | None = runtime(None)
    epoch_unit: str = "clips"
    lr_milestones: tuple[int, ...] = ()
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
    width: float = 0.25
    spatial: tuple[str, ...] | None = None
    temporal: tuple[str, ...] | None = None
    objectives: tuple[str, ...] | None = None
    loss_weights: dict[str, float] | None = None
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    # seed, device, amp (False: float32 on CUDA too, as precision "fp32") and keep_last: RunSettings'.
    precision: str = runtime("auto")  # auto (bf16 on CUDA and on CPUs with AMX or AVX-512 BF16), fp32 or bf16
    compile: bool = runtime(False)
    compile_backend: str = runtime("inductor")  # torch.compile's backend ("aot_eager": traced, not code-generated)
    layout: str = runtime("auto")  # the 3-D convolutions' memory format: auto (channels-last on the CPU), channels-last, contiguous
    save_every: int = runtime(0)  # steps between checkpoints; 0: at the end of every epoch
    init: str | None = None  # weights to start from (a checkpoint or a run folder): not a resume
    probe_every: int = runtime(100)  # steps between downstream probes (compass.probe); 0: none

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
