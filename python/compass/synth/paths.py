"""Smooth 6-DoF camera paths along a route, in TartanAir's conventions.

A route is a polyline in the ground plane (NED: x north, y east; z down, so heights are
negative z). The camera follows a Catmull-Rom spline through jittered route points at a
constant speed, looking along its direction of motion with added yaw, pitch and roll
oscillations; "Hard" paths are faster and turn more, as TartanAir's. Scenes keep their
obstacles at least the route's clearance away, so a path never passes through geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from compass.geometry import quaternion_from_euler

__all__ = ["PathStyle", "STYLES", "camera_path"]


@dataclass(frozen=True)
class PathStyle:
    """How a camera moves: speed (m/frame), oscillation amplitudes (rad) and their period."""

    speed: float
    yaw: float
    pitch: float
    roll: float
    height_wobble: float
    period_frames: float


STYLES = {
    "Easy": PathStyle(speed=0.2, yaw=0.08, pitch=0.05, roll=0.03, height_wobble=0.1, period_frames=90.0),
    "Hard": PathStyle(speed=0.45, yaw=0.35, pitch=0.15, roll=0.15, height_wobble=0.35, period_frames=40.0),
}


def _catmull_rom(points: np.ndarray, closed: bool, samples_per_segment: int = 64) -> np.ndarray:
    """A dense polyline through `points` (M x 3)."""
    pts = np.concatenate([points[-1:], points, points[:2]]) if closed else np.concatenate(
        [points[:1], points, points[-1:]]
    )
    segments = len(points) if closed else len(points) - 1
    t = np.linspace(0, 1, samples_per_segment, endpoint=False)[:, None]
    out = []
    for i in range(segments):
        p0, p1, p2, p3 = pts[i], pts[i + 1], pts[i + 2], pts[i + 3]
        out.append(
            0.5
            * (
                2 * p1
                + (-p0 + p2) * t
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3
            )
        )
    dense = np.concatenate(out)
    return np.concatenate([dense, dense[:1]]) if closed else np.concatenate([dense, points[-1:]])


def camera_path(
    route: np.ndarray,
    height: float,
    frames: int,
    style: PathStyle,
    rng: np.random.Generator,
    jitter: float,
    closed: bool = True,
) -> np.ndarray:
    """Camera poses (frames x 7: tx ty tz qx qy qz qw, camera-to-world, NED) along `route`.

    Args:
        route: (M, 2) route points (x, y) in metres.
        height: Camera height above the ground (metres, positive).
        frames: Number of poses.
        style: Speed and oscillations (``STYLES["Easy"]`` or ``["Hard"]``).
        rng: Random generator (the path's jitter, phase and start).
        jitter: Largest sideways offset of a route point (metres); keep it below the clearance.
        closed: Whether the route is a loop.
    """
    pts = np.asarray(route, dtype=np.float64)
    offsets = rng.uniform(-jitter, jitter, size=pts.shape)
    z = -height + rng.uniform(-style.height_wobble, style.height_wobble, size=(len(pts), 1))
    control = np.concatenate([pts + offsets, z], axis=1)
    dense = _catmull_rom(control, closed)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    start = rng.uniform(0, total) if closed else 0.0
    s = start + style.speed * np.arange(frames)
    s = np.mod(s, total) if closed else np.minimum(s, total - 1e-6)
    pos = np.stack([np.interp(s, arc, dense[:, k]) for k in range(3)], axis=1)
    ahead = np.mod(s + 0.5, total) if closed else np.minimum(s + 0.5, total)
    nxt = np.stack([np.interp(ahead, arc, dense[:, k]) for k in range(3)], axis=1)
    d = nxt - pos
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    phase = rng.uniform(0, 2 * math.pi, size=3)
    w = 2 * math.pi / style.period_frames
    i = np.arange(frames)
    yaw = heading + style.yaw * np.sin(w * i + phase[0])
    pitch = style.pitch * np.sin(0.7 * w * i + phase[1])
    roll = style.roll * np.sin(1.3 * w * i + phase[2])
    q = quaternion_from_euler(yaw, pitch, roll)
    return np.concatenate([pos, q], axis=1)
