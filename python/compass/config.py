"""Frozen dataclass configs of a pretraining run, saved as ``config.json`` beside checkpoints."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["DataConfig", "OptimConfig", "PRESET_CONFIGS", "PretrainConfig"]


@dataclass(frozen=True)
class DataConfig:
    """What the loader feeds (see ``compass.data.LoaderConfig`` for the meaning)."""

    root: str | None = None  # None: the built-in default set (compass.synth.default_dataset)
    size: tuple[int, int] = (64, 64)
    num_blocks: int = 4
    batch_size: int = 8
    threads: int = 0
    prefetch: int = 3
    cache_bytes: int = 2 << 30
    hflip: float = 0.5
    crop_scale: tuple[float, float] = (0.6, 1.0)
    color_jitter: tuple[float, float, float] = (0.3, 0.3, 0.3)
    depth_max: float = 100.0
    depth_scale: float = 0.1
    flow_scale: float = 0.1
    on_error: str = "raise"  # or "skip": leave damaged trajectories and broken clips out, counted


@dataclass(frozen=True)
class OptimConfig:
    """Adam, as DPC/MemDPC (docs/reference.md, section 4)."""

    lr: float = 1e-3
    weight_decay: float = 1e-5
    epochs: int = 4
    max_steps: int | None = None


@dataclass(frozen=True)
class PretrainConfig:
    """A whole run. `spatial`, `temporal`, `loss_weights`, `graph_variant` and `graph_options`
    override the preset's graph (``compass.models.graph.GRAPH_VARIANTS`` and ``GRAPH_OPTIONS``)."""

    preset: str = "compass"
    graph_variant: str = "paper"
    graph_options: dict[str, str] | None = None
    width: float = 0.25
    spatial: tuple[str, ...] | None = None
    temporal: tuple[str, ...] | None = None
    loss_weights: dict[str, float] | None = None
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    seed: int = 0
    device: str = "auto"
    amp: bool = True  # bfloat16 autocast on CUDA
    amp_cpu: bool = False  # ... and on the CPU too
    compile: bool = False
    compile_backend: str = "inductor"  # torch.compile's backend ("aot_eager": traced, not code-generated)
    save_every: int = 0  # steps between checkpoints; 0: at the end of every epoch

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    def save(self, path: Path, graph: dict[str, Any] | None = None) -> None:
        """Writes the run's settings (and, if given, the resolved graph as ``graph``) atomically."""
        from compass.utils.files import write_json_atomic

        write_json_atomic(path, {**asdict(self), **({"graph": graph} if graph is not None else {})})

    @staticmethod
    def from_dict(d: dict[str, Any]) -> PretrainConfig:
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.get("data", {}).items()}
        data = DataConfig(**fields)
        optim = OptimConfig(**d.get("optim", {}))
        rest: dict[str, Any] = {k: tuple(v) if k in ("spatial", "temporal") and v is not None else v
                                for k, v in d.items() if k not in ("data", "optim", "graph")}
        return PretrainConfig(data=data, optim=optim, **rest)


# `--preset-config`: the CPU default, and the authors' settings for GPUs (docs/reference.md, section 4).
PRESET_CONFIGS = {
    "cpu": PretrainConfig(),
    "paper": PretrainConfig(
        width=1.0,
        data=DataConfig(size=(128, 128), num_blocks=4, batch_size=16, cache_bytes=0),
        optim=OptimConfig(lr=1e-3, weight_decay=1e-5, epochs=600),
    ),
}
