"""Vehicle steering (docs/reference.md, section 6.1): the last frame's steering, normalised to
[0, 1], from clips of 2 RGB frames; L1 error as the paper reports it."""

from __future__ import annotations

import numpy as np

from compass.tasks.spec import RegressionTask, TrainingSettings

__all__ = ["RACING", "racing_metrics"]


def racing_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Mean absolute steering error."""
    return {"l1": float(np.abs(pred[:, 0] - target[:, 0]).mean())}


RACING = RegressionTask(
    name="racing",
    target="steering",
    columns=("steering",),
    clip_len=2,
    annotations={
        "seen": ("racing_seen_train_ann.json", "racing_seen_val_ann.json", "racing_seen_test_ann.json"),
        "unseen": ("racing_unseen_train_ann.json", "racing_unseen_val_ann.json", "racing_unseen_test_ann.json"),
    },
    default_split="unseen",
    metrics=racing_metrics,
    defaults=TrainingSettings(size=(64, 64), width=0.25, batch_size=16, epochs=5, lr=1e-3),
    # The reference: 224x224 (aspect not kept), batch 32, 16 epochs, Adam 1e-4, /10 after epoch
    # 8, no augmentation; the paper reports L1 (the code trained with MSE: --loss mse).
    paper=TrainingSettings(size=(224, 224), width=1.0, batch_size=32, epochs=16, lr=1e-4, lr_milestones=(8,)),
)
