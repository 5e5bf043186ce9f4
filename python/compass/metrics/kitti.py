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

from compass.metrics.trajectory import align_sim3, per_frame_scale

__all__ = ["LENGTHS", "evaluate", "kitti_errors", "path_length", "rpe"]

LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)


def _rotation_angle(r: np.ndarray) -> np.ndarray:
    d = (r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1) / 2
    return np.asarray(np.arccos(np.clip(d, -1.0, 1.0)))


def kitti_errors(gt: np.ndarray, est: np.ndarray, protocol: str = "devkit") -> dict[str, Any]:
    """t_rel (%), r_rel (deg / 100 m), the number of segments and ``per_length``: for each
    length with a segment, its t_rel, r_rel and segment count (the table the devkit prints).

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
    lengths: list[int] = []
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
        lengths.append(length)
    if not per_length:
        raise ValueError(f"the ground-truth path is {dist[-1]:.1f} m long: no 100 m segment")
    if protocol == "devkit":
        t = float(np.concatenate([p[0] for p in per_length]).mean())
        r = float(np.concatenate([p[1] for p in per_length]).mean())
    else:
        t = float(np.mean([p[0].mean() for p in per_length]))
        r = float(np.mean([p[1].mean() for p in per_length]))
    table = [{"length": length, "t_rel": 100 * float(p[0].mean()), "r_rel": math.degrees(float(p[1].mean())) * 100,
              "segments": len(p[0])} for length, p in zip(lengths, per_length, strict=True)]
    return {"t_rel": 100 * t, "r_rel": math.degrees(r) * 100, "segments": int(sum(len(p[0]) for p in per_length)),
            "per_length": table}


def path_length(poses: np.ndarray) -> float:
    """The length (m) of the path through the poses' positions."""
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


def rpe(gt: np.ndarray, est: np.ndarray, delta: int | None = 1, pairs: int | None = None, seed: int = 0) -> tuple[float, float, str]:
    """Relative pose error: the mean over frame pairs (i, j) of the translation (m) and the
    rotation angle (deg) of ``inv(inv(G_i) G_j) inv(E_i) E_j``.

    Args:
        delta: Pairs (i, i + delta) for every i: the drift over `delta` frames.
        pairs: Instead, this many ordered pairs (i, j) drawn uniformly from all frames (i = j and
            i > j included), as the COMPASS/TartanVO evaluator does with 10,000 (unseeded there,
            seeded here).

    Returns:
        (translation error in m, rotation error in deg, what the pairs were).
    """
    n = len(gt)
    if pairs is not None:
        rng = np.random.default_rng(seed)
        i, j = rng.integers(0, n, pairs), rng.integers(0, n, pairs)
        what = f"{pairs} random frame pairs (seed {seed})"
    else:
        step = int(delta or 1)
        if not 1 <= step < n:
            raise ValueError(f"RPE delta must be between 1 and {n - 1} frames, got {step}")
        i = np.arange(n - step)
        j = i + step
        what = f"every pair {step} frame{'s' if step > 1 else ''} apart"
    err = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[j]) @ (np.linalg.inv(est[i]) @ est[j])
    t = float(np.linalg.norm(err[:, :3, 3], axis=1).mean())
    r = float(np.degrees(_rotation_angle(err[:, :3, :3])).mean())
    return t, r, what


def evaluate(gt: np.ndarray, est: np.ndarray, protocol: str = "devkit", scale: str = "none",
             rpe_delta: int | None = None, rpe_pairs: int | None = None, seed: int = 0) -> dict[str, Any]:
    """Scale handling, then the KITTI metric, ATE and RPE.

    Args:
        gt, est: (N, 4, 4) poses, the same frame convention, paired frame by frame.
        protocol: ``devkit`` or ``reference``.
        scale: ``none``, ``per-frame`` (each step to the ground-truth step length) or ``sim3``
            (one 7-DoF Umeyama alignment).
        rpe_delta, rpe_pairs: The RPE's pairs (see :func:`rpe`); by default consecutive frames
            for ``devkit`` and 10,000 random pairs for ``reference`` (as the authors' score files).

    Returns:
        ``t_rel`` (%), ``r_rel`` (deg/100 m), ``segments`` and ``per_length`` (None, 0 and [] for
        a path under 100 m, with ``note`` saying so), ``ate`` (m, RMSE of positions after the
        alignment ``ate_alignment`` names) with ``ate_mean``, ``ate_median`` and ``ate_max``,
        ``rpe_t`` (m), ``rpe_r`` (deg), ``rpe_pairs`` (what they were), ``path_ratio`` (the
        estimate's path length over the ground truth's) and ``hint`` when that ratio says an
        up-to-scale estimate was scored without a scale alignment, ``protocol``, ``scale``,
        ``frames``, ``gt`` and ``estimate`` (the poses scored, both from the identity).
    """
    if len(gt) != len(est):
        raise ValueError(f"ground truth has {len(gt)} poses, the estimate {len(est)}: pair them first")
    if scale not in ("none", "per-frame", "sim3"):
        raise ValueError(f"unknown scale mode {scale!r} (none, per-frame, sim3)")
    # Both re-anchored at the identity, as the reference evaluator does.
    gt = np.linalg.inv(gt[0]) @ gt
    est = np.linalg.inv(est[0]) @ est
    fitted = 1.0
    if scale == "per-frame":
        est = per_frame_scale(est, gt)
    elif scale == "sim3":
        est, fitted = align_sim3(est, gt, with_scale=True)
    out: dict[str, Any] = {"protocol": protocol, "scale": scale, "frames": len(gt)}
    try:
        out |= kitti_errors(gt, est, protocol)
    except ValueError as e:  # under 100 m: no KITTI segment, but ATE and RPE still mean something
        if len(gt) != len(est) or protocol not in ("devkit", "reference"):
            raise
        out |= {"t_rel": None, "r_rel": None, "segments": 0, "per_length": [], "note": str(e)}
    with_scale = scale == "sim3"
    aligned, s = align_sim3(est, gt, with_scale=with_scale)
    errors = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    out["ate"] = float(np.sqrt((errors**2).mean()))
    out["ate_mean"], out["ate_median"], out["ate_max"] = (float(f(errors)) for f in (np.mean, np.median, np.max))
    # An up-to-scale estimate (monocular, or motions of unit length) scored without a scale
    # alignment gets errors of tens of per cent that say nothing about its shape.
    ratio = path_length(est) / max(path_length(gt), 1e-12)
    out["path_ratio"] = ratio
    if scale == "none" and not 0.8 <= ratio <= 1.25:
        out["hint"] = (f"the estimate's path is {ratio:.2f} times the ground truth's: if it is up to scale "
                       "(monocular, or normalised motions), pass --align per-frame or --align sim3")
    # (Under sim3 the estimate is already aligned; the scale that alignment found is reported.)
    out["ate_alignment"] = (f"sim(3), 7-DoF Umeyama (scale {fitted * s:.4f})" if with_scale
                            else "rigid, 6-DoF Umeyama (no scale)")
    if rpe_pairs is None and rpe_delta is None and protocol == "reference":
        rpe_pairs = 10_000
    out["rpe_t"], out["rpe_r"], out["rpe_pairs"] = rpe(gt, est, rpe_delta, rpe_pairs, seed)
    out["gt"], out["estimate"] = gt, est
    return out
