"""Drone velocity (docs/reference.md, section 6.2): the last frame's command ``[vx, vy, vz,
vyaw]`` from clips of 3 RGB frames, normalised to [-1, 1] with the reference ranges; errors per
axis in m/s and rad/s."""

from __future__ import annotations

import numpy as np

from compass.tasks.spec import RegressionTask, TrainingSettings

__all__ = ["AXES", "DRONE", "drone_denormalize", "drone_metrics", "drone_normalize"]

# The reference's ranges of vx, vy, vz (m/s) and vyaw (rad/s).
DRONE_LO = np.array([-1.0, -3.0, -3.0, -1.0], np.float32)
DRONE_HI = np.array([7.0, 3.0, 3.0, 1.0], np.float32)
AXES = ("vx_m_s", "vy_m_s", "vz_m_s", "vyaw_rad_s")


def drone_normalize(v: np.ndarray) -> np.ndarray:
    """Velocities to [-1, 1]: ``2 (v - lo) / (hi - lo) - 1``."""
    return np.asarray(2 * (v - DRONE_LO) / (DRONE_HI - DRONE_LO) - 1, np.float32)


def drone_denormalize(v: np.ndarray) -> np.ndarray:
    """The inverse of :func:`drone_normalize`."""
    return np.asarray((v + 1) / 2 * (DRONE_HI - DRONE_LO) + DRONE_LO)


def drone_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Mean absolute error per axis after de-normalising, and their mean."""
    err = np.abs(drone_denormalize(pred) - drone_denormalize(target)).mean(axis=0)
    return {f"mae_{a}": float(e) for a, e in zip(AXES, err)} | {"mae_mean": float(err.mean())}


DRONE = RegressionTask(
    name="drone",
    target="vel",
    columns=("vx", "vy", "vz", "vyaw"),
    clip_len=3,
    annotations={"default": ("drone_train_ann.json", "drone_val_ann.json", "drone_test_ann.json")},
    default_split="default",
    metrics=drone_metrics,
    normalize=drone_normalize,
    denormalize=drone_denormalize,
    defaults=TrainingSettings(size=(64, 64), width=0.25, batch_size=16, epochs=5, lr=1e-3, loss="mse"),
    # The reference: short side 224 (aspect kept), RandomResizedCrop for training, batch 32,
    # 15 epochs, Adam 1e-4, /10 after epoch 8, MSE on the normalised velocities.
    paper=TrainingSettings(size=None, width=1.0, batch_size=32, epochs=15, lr=1e-4, lr_milestones=(8,), loss="mse",
                           crop_scale=(0.08, 1.0)),
)
