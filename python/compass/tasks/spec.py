"""The interface of a regression task on annotated clips (steering, velocity): what it reads
from the annotations, how its targets are normalised, how its error is measured, and the
reference code's training settings. ``racing.py`` and ``drone.py`` each define one; the table
is :mod:`compass.tasks`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["RegressionTask", "TrainingSettings"]


@dataclass(frozen=True)
class TrainingSettings:
    """Training settings of a task (the CPU-sized defaults, or the paper's reference code)."""

    size: tuple[int, int] | None  # (H, W); None: the short side set to `short_side`, aspect kept
    width: float
    batch_size: int
    epochs: int
    lr: float
    lr_milestones: tuple[int, ...] = ()  # epochs after which the learning rate drops by 10
    loss: str = "l1"
    crop_scale: tuple[float, float] = (1.0, 1.0)  # RandomResizedCrop's area range; (1, 1): none
    short_side: int = 224


@dataclass(frozen=True)
class RegressionTask:
    """A task on clips of annotated RGB frames; the target is the last frame's.

    Attributes:
        name: ``racing`` or ``drone``.
        target: Annotation key of the target (``steering``, ``vel``).
        columns: Names of the target's components (prediction files use them).
        clip_len: Frames per clip.
        annotations: Split name -> (training, validation, test) annotation files in the set's
            folder. Every choice (epoch, learning rate, penalty) is made on validation; test is
            scored once. A set that ships no validation file gets one carved from its training
            videos, and one that ships no test file (the reference drone set) has its validation
            file scored as test (:func:`compass.data.clips.split_clips`).
        default_split: The split used when none is given.
        metrics: (predictions, targets), both normalised -> metrics by name (no prefix); the
            last is the one choices are made by.
        normalize, denormalize: Raw target <-> what the model regresses (identity for None).
        defaults: Settings of the CPU-sized default run.
        paper: The reference code's settings (``--scale paper``).
    """

    name: str
    target: str
    columns: tuple[str, ...]
    clip_len: int
    annotations: dict[str, tuple[str, str, str]]
    default_split: str
    metrics: Callable[[np.ndarray, np.ndarray], dict[str, float]]
    defaults: TrainingSettings
    paper: TrainingSettings
    normalize: Callable[[np.ndarray], np.ndarray] | None = None
    denormalize: Callable[[np.ndarray], np.ndarray] | None = None
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def outputs(self) -> int:
        return len(self.columns)

    def to_model(self, raw: np.ndarray) -> np.ndarray:
        """Raw targets (N, outputs) as the model regresses them."""
        raw = np.asarray(raw, np.float32)
        return np.asarray(self.normalize(raw), np.float32) if self.normalize is not None else raw

    def to_raw(self, values: np.ndarray) -> np.ndarray:
        """Model outputs (N, outputs) in the target's own units."""
        values = np.asarray(values, np.float32)
        return np.asarray(self.denormalize(values), np.float32) if self.denormalize is not None else values

    def score(self, pred: np.ndarray, target: np.ndarray, part: str) -> dict[str, float]:
        """The metrics of `pred` against `target` named for the part scored (``val_l1``,
        ``test_l1``)."""
        return {f"{part}_{k}": v for k, v in self.metrics(pred, target).items()}

    @property
    def primary(self) -> str:
        """The name of the metric choices are made by (``l1``, ``mae_mean``)."""
        zero = np.zeros((1, self.outputs), np.float32)
        return list(self.metrics(zero, zero))[-1]

    @property
    def primary_metric(self) -> str:
        """The validation metric the best epoch is chosen by (``val_l1``)."""
        return f"val_{self.primary}"
