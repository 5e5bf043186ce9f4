"""What every run's settings share, and which settings a resumed run may change.

A setting marked with :func:`runtime` says where and how fast a run computes, how long it goes
on or what it keeps (device, threads, epochs, checkpoints kept); every other setting shapes the
model, the data or the schedule, and a checkpoint resumes only under the same value.
:func:`runtime_settings` reads the marks, so that the list is written once, beside each field.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from typing import Any

__all__ = ["FinetuneSettings", "RunSettings", "runtime", "runtime_settings"]

_RUNTIME = "runtime"


def runtime(default: Any) -> Any:
    """A dataclass field with `default` that a resumed run may change."""
    return field(default=default, metadata={_RUNTIME: True})


def runtime_settings(config: Any, prefix: str = "") -> tuple[str, ...]:
    """The dotted names of the settings of `config` (a dataclass or its class) marked
    :func:`runtime`, nested dataclasses' included (``data.loader.num_threads``)."""
    names: list[str] = []
    for f in fields(config):
        if f.metadata.get(_RUNTIME):
            names.append(prefix + f.name)
            continue
        value = getattr(config, f.name, None) if not isinstance(config, type) else _default(f)
        if is_dataclass(value):
            names += runtime_settings(value, f"{prefix}{f.name}.")
    return tuple(names)


def _default(f: Any) -> Any:
    return f.default_factory() if f.default_factory is not MISSING else f.default


@dataclass(frozen=True, kw_only=True)
class RunSettings:
    """The settings of every run: pretraining, fine-tuning and visual odometry.

    Attributes:
        seed: Seed of initialisation, sampling and augmentation.
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
        amp: bfloat16 autocast where it pays (CUDA; see ``training.Precision``).
        keep_last: Checkpoints kept, the newest (0: all); a run chosen on validation keeps the
            chosen one too.
    """

    seed: int = 0
    device: str = runtime("auto")
    amp: bool = runtime(True)
    keep_last: int = runtime(3)


@dataclass(frozen=True, kw_only=True)
class FinetuneSettings(RunSettings):
    """The settings a fine-tuning run (a regression task, or visual odometry) adds.

    Attributes:
        checkpoint: Starting weights (a pretraining checkpoint, a fine-tuned model, a run
            folder, or a reference ``.pth.tar``); None trains from scratch.
        freeze: Train the head only.
        width: Encoder width from scratch (a checkpoint brings its own).
        batch_size: Clips per batch.
        threads: Loader threads decoding frames (0: every available core).
    """

    checkpoint: str | None = None
    freeze: bool = False
    width: float = 0.25
    batch_size: int = 16
    threads: int = runtime(0)
