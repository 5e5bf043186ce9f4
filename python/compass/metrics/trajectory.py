"""Trajectories as (N, 4, 4) camera-to-world matrices: readers of the formats in use, frame
conversion and alignment (Umeyama sim(3), per-frame scale)."""

from __future__ import annotations

import math

from pathlib import Path

import numpy as np

from compass.errors import MissingFileError, ParseError
from compass.geometry import matrix_to_quat, quat_to_matrix, rotvec_to_matrix

__all__ = ["FORMATS", "align_sim3", "associate", "read_times", "cam_to_ned", "chain", "motions", "ned_to_cam", "per_frame_scale",
           "read_trajectory", "to_tum_lines", "to_kitti_lines"]

FORMATS = ("kitti", "tum", "tartanair", "motion")
# (x, y, z)_camera -> (z, x, y)_NED: P_ned = T P_cam T^-1 (the reference code's kitti2tartan).
T = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


# The largest magnitude a pose or time value may have: 1e7 m is beyond any trajectory (the
# Earth's diameter is 1.3e7 m) and keeps products of poses far from overflow.
MAX_ABS = 1e7
# The most frame pairs RPE draws (memory: about 100 bytes each).
MAX_RPE_PAIRS = 10_000_000


def _rows(path: Path, width: int, stamps: int = 0) -> np.ndarray:
    """The numbers of each pose line; the first `stamps` columns are times (finite, any size),
    the rest pose values (finite, at most ``MAX_ABS`` in magnitude)."""
    if not path.is_file():
        raise MissingFileError(f"{path}: trajectory file not found")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            raise ParseError(f"{path}:{n}: not numbers") from None
        if len(values) != width:
            raise ParseError(f"{path}:{n}: expected {width} numbers, found {len(values)}")
        bad = next((v for k, v in enumerate(values) if not math.isfinite(v) or (k >= stamps and abs(v) > MAX_ABS)), None)
        if bad is not None:
            raise ParseError(f"{path}:{n}: {bad!r} is not a pose value (NaN, inf, or beyond {MAX_ABS:g} in magnitude)")
        rows.append(values)
    if not rows:
        raise ParseError(f"{path}: no poses")
    return np.array(rows)


def _poses(t: np.ndarray, r: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3], out[:, :3, 3] = r, t
    return out


def chain(steps: np.ndarray) -> np.ndarray:
    """Relative motions (N-1, 4, 4), P_i^-1 P_{i+1}, chained from the identity into N poses."""
    poses = [np.eye(4)]
    for m in steps:
        poses.append(poses[-1] @ m)
    return np.array(poses)


def motions(poses: np.ndarray) -> np.ndarray:
    """P_i^-1 P_{i+1} with full matrix inverses (ground-truth rotations are not exactly orthonormal)."""
    return np.asarray(np.linalg.inv(poses[:-1]) @ poses[1:])


def ned_to_cam(poses: np.ndarray) -> np.ndarray:
    return np.asarray(np.linalg.inv(T) @ poses @ T)


def cam_to_ned(poses: np.ndarray) -> np.ndarray:
    return np.asarray(T @ poses @ np.linalg.inv(T))


def read_trajectory(path: str | Path, fmt: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Reads poses in the KITTI camera frame: (N, 4, 4) and TUM stamps (or None).

    Formats: ``kitti`` (12 numbers per line, camera frame), ``tum`` (stamp tx ty tz qx qy qz qw,
    camera frame), ``tartanair`` (tx ty tz qx qy qz qw, NED), ``motion`` (tx ty tz rx ry rz per
    frame pair, NED, chained from the identity).

    Raises:
        MissingFileError, ParseError: naming the file (and the line).
    """
    path = Path(path)
    if fmt == "kitti":
        rows = _rows(path, 12)
        return _poses(rows[:, [3, 7, 11]], rows.reshape(-1, 3, 4)[:, :, :3]), None
    if fmt == "tum":
        rows = _rows(path, 8, stamps=1)
        return _poses(rows[:, 1:4], quat_to_matrix(rows[:, 4:8])), rows[:, 0]
    if fmt == "tartanair":
        rows = _rows(path, 7)
        return ned_to_cam(_poses(rows[:, :3], quat_to_matrix(rows[:, 3:7]))), None
    if fmt == "motion":
        rows = _rows(path, 6)
        return ned_to_cam(chain(_poses(rows[:, :3], rotvec_to_matrix(rows[:, 3:6])))), None
    raise ValueError(f"unknown trajectory format {fmt!r} (known: {', '.join(FORMATS)})")


def read_times(path: str | Path) -> np.ndarray:
    """One timestamp (s) per line, as KITTI's ``times.txt``.

    Raises:
        MissingFileError, ParseError: naming the file (and the line).
    """
    return np.asarray(_rows(Path(path), 1, stamps=1)[:, 0])


def associate(gt_stamps: np.ndarray, est_stamps: np.ndarray, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Pairs each estimated pose with the ground-truth pose nearest in time, as evo and the TUM
    tools do: pairs further apart than `max_diff` seconds are dropped, and each ground-truth pose
    is used once. Returns the (ground truth, estimate) indices, in time order."""
    order = np.argsort(gt_stamps)
    sorted_gt = gt_stamps[order]
    pos = np.clip(np.searchsorted(sorted_gt, est_stamps), 1, len(sorted_gt) - 1)
    left, right = sorted_gt[pos - 1], sorted_gt[pos]
    nearest = np.where(np.abs(est_stamps - left) <= np.abs(right - est_stamps), pos - 1, pos)
    diff = np.abs(sorted_gt[nearest] - est_stamps)
    keep = np.flatnonzero(diff <= max_diff)
    gi, ei = order[nearest[keep]], keep
    _, first = np.unique(gi, return_index=True)  # one estimate per ground-truth pose
    first.sort()
    return gi[first], ei[first]


def per_frame_scale(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Each estimated step rescaled to the ground-truth step length (the reference test path)."""
    em, gm = motions(est), motions(gt)
    norm = np.linalg.norm(em[:, :3, 3], axis=1, keepdims=True)
    em[:, :3, 3] *= np.linalg.norm(gm[:, :3, 3], axis=1, keepdims=True) / np.maximum(norm, 1e-12)
    return np.asarray(est[0] @ chain(em))


def align_sim3(est: np.ndarray, gt: np.ndarray, with_scale: bool = True) -> tuple[np.ndarray, float]:
    """Umeyama alignment of the estimated positions to the ground truth's (7-DoF with scale,
    6-DoF without); returns the aligned poses and the scale."""
    x, y = est[:, :3, 3], gt[:, :3, 3]
    mx, my = x.mean(0), y.mean(0)
    cov = (y - my).T @ (x - mx) / len(x)
    u, d, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1
    r = u @ s @ vt
    scale = float(np.trace(np.diag(d) @ s) / ((x - mx) ** 2).sum(1).mean()) if with_scale else 1.0
    t = my - scale * r @ mx
    out = est.copy()
    out[:, :3, :3] = r @ est[:, :3, :3]
    out[:, :3, 3] = scale * (r @ x.T).T + t
    return out, scale


def to_kitti_lines(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.6e}" for v in p[:3].reshape(-1)) + "\n" for p in poses)


def to_tum_lines(poses: np.ndarray, stamps: np.ndarray) -> str:
    q = matrix_to_quat(poses[:, :3, :3])
    return "".join(f"{s:.6f} " + " ".join(f"{v:.9f}" for v in (*p[:3, 3], *qq)) + "\n" for s, p, qq in zip(stamps, poses, q))
