"""The KITTI odometry metric over 100, 200, ..., 800 m, in two protocols, with ATE and RPE.

- ``devkit`` (the official KITTI devkit): a segment starts every 10 frames; t_rel and r_rel
  are plain means over all segments.
- ``reference`` (the COMPASS/TartanVO evaluator, docs/reference.md, section 7): a segment starts at every
  frame; the errors are averaged per length, then over lengths.

Segment lengths come from the ground truth's path; the end frame is the first whose distance
exceeds start + L. The error of a segment is ``inv(inv(E_s) E_e) (inv(G_s) G_e)``: its rotation
angle and translation norm divided by L. Reported: t_rel in %, r_rel in degrees per 100 m.
Pose inverses are full matrix inverses (ground-truth rotations are not exactly orthonormal).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from compass.metrics.trajectory import align_sim3, motions, per_frame_scale

__all__ = ["LENGTHS", "evaluate", "kitti_errors"]

LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)


def _rotation_angle(r: np.ndarray) -> np.ndarray:
    d = (r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1) / 2
    return np.asarray(np.arccos(np.clip(d, -1.0, 1.0)))


def kitti_errors(gt: np.ndarray, est: np.ndarray, protocol: str = "devkit") -> dict[str, Any]:
    """t_rel (%), r_rel (deg / 100 m) and the number of segments.

    Raises:
        ValueError: For an unknown protocol, trajectories of different lengths, or a path
            shorter than 100 m (no segment).
    """
    if protocol not in ("devkit", "reference"):
        raise ValueError(f"unknown protocol {protocol!r} (devkit, reference)")
    if len(gt) != len(est):
        raise ValueError(f"ground truth has {len(gt)} poses, the estimate {len(est)}")
    step = 10 if protocol == "devkit" else 1
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    per_length: list[tuple[np.ndarray, np.ndarray]] = []
    inv_gt, inv_est = np.linalg.inv(gt), np.linalg.inv(est)
    for length in LENGTHS:
        first = np.arange(0, len(gt), step)
        last = np.searchsorted(dist, dist[first] + length, side="right")
        ok = last < len(gt)
        first, last = first[ok], last[ok]
        if len(first) == 0:
            continue
        delta_gt = inv_gt[first] @ gt[last]
        delta_est = inv_est[first] @ est[last]
        err = np.linalg.inv(delta_est) @ delta_gt
        per_length.append((np.linalg.norm(err[:, :3, 3], axis=1) / length, _rotation_angle(err[:, :3, :3]) / length))
    if not per_length:
        raise ValueError(f"the ground-truth path is {dist[-1]:.1f} m long: no 100 m segment")
    if protocol == "devkit":
        t = float(np.concatenate([p[0] for p in per_length]).mean())
        r = float(np.concatenate([p[1] for p in per_length]).mean())
    else:
        t = float(np.mean([p[0].mean() for p in per_length]))
        r = float(np.mean([p[1].mean() for p in per_length]))
    return {"t_rel": 100 * t, "r_rel": math.degrees(r) * 100, "segments": int(sum(len(p[0]) for p in per_length))}


def evaluate(gt: np.ndarray, est: np.ndarray, protocol: str = "devkit", scale: str = "none") -> dict[str, Any]:
    """Scale handling, then the KITTI metric, ATE (m, RMSE after a rigid or sim(3) alignment)
    and RPE over consecutive frames (translation m, rotation deg).

    Args:
        gt, est: (N, 4, 4) poses, the same frame convention.
        protocol: ``devkit`` or ``reference``.
        scale: ``none``, ``per-frame`` (each step to the ground-truth step length) or ``sim3``
            (one 7-DoF Umeyama alignment).
    """
    if scale not in ("none", "per-frame", "sim3"):
        raise ValueError(f"unknown scale mode {scale!r} (none, per-frame, sim3)")
    # Both re-anchored at the identity, as the reference evaluator does.
    gt = np.linalg.inv(gt[0]) @ gt
    est = np.linalg.inv(est[0]) @ est
    if scale == "per-frame":
        est = per_frame_scale(est, gt)
    elif scale == "sim3":
        est, _ = align_sim3(est, gt, with_scale=True)
    out = {"protocol": protocol, "scale": scale, **kitti_errors(gt, est, protocol)}
    aligned, s = align_sim3(est, gt, with_scale=scale == "sim3")
    out["ate"] = float(np.sqrt(((aligned[:, :3, 3] - gt[:, :3, 3]) ** 2).sum(1).mean()))
    err = np.linalg.inv(motions(est)) @ motions(gt)
    out["rpe_t"] = float(np.linalg.norm(err[:, :3, 3], axis=1).mean())
    out["rpe_r"] = float(np.degrees(_rotation_angle(err[:, :3, :3])).mean())
    out["estimate"] = est
    return out
