"""The odometry set in KITTI's layout: ``sequences/XX/image_2/NNNNNN.png``, ``times.txt``,
``calib.txt``, ``poses/XX.txt`` (3x4 row-major camera-to-world in the camera frame of frame 0:
x right, y down, z forward), plus exact flow for visual-odometry training,
``sequences/XX/flow/NNNNNN_MMMMMM_{flow,mask}.npy`` (TartanAir's conventions).

Car-like drives through large city loops at about 1 m per frame (10 Hz). Sequences 09 and 10,
the test sequences of the KITTI protocol, are at least ``long_m`` (default 1 km) long, so the
100-800 m segments of the KITTI metric exist.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from compass import _loader
from compass.geometry import quat_to_matrix, quaternion_from_euler
from compass.synth import scenes
from compass.synth.common import MARKER, Progress, dense_loop, seed_of, tangents, write_json_atomic, write_text_atomic

__all__ = ["KittiSpec", "ned_to_kitti", "write_kitti"]

CHUNK = 32
# (x, y, z)_camera -> (z, x, y)_NED, as the reference code's kitti2tartan (docs/reference.md, section 8.2).
A = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class KittiSpec:
    """What to generate: sequences 00..`sequences - 1` of `frames` frames (09 and 10 at least
    `long_m` metres), images of `size` (H, W)."""

    sequences: int = 11
    frames: int = 300
    long_m: float = 1000.0
    speed: float = 1.0
    size: tuple[int, int] = (128, 416)
    seed: int = 0
    version: int = 1


def city(seed: int, sequence: int, loop_m: float) -> tuple[dict[str, Any], np.ndarray]:
    """A city loop of about `loop_m` metres with buildings along both sides of the road."""
    rng = np.random.default_rng(seed_of(seed, "kitti", sequence))
    radius = loop_m / (2 * math.pi)
    road = dense_loop(radius, [(2, rng.uniform(0.05, 0.2), rng.uniform(0, 6.3)), (3, rng.uniform(0, 0.08), rng.uniform(0, 6.3))], 4000)
    tang = tangents(road)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(road, axis=0), axis=1))])
    objects: list[dict[str, Any]] = [scenes.ground(scenes.material("noise", (0.25, 0.25, 0.27), (0.35, 0.35, 0.36), 0.8))]
    palettes = [(0.7, 0.45, 0.35), (0.65, 0.65, 0.7), (0.8, 0.75, 0.6), (0.45, 0.5, 0.6), (0.75, 0.7, 0.65)]
    s = 0.0
    while s < arc[-1]:
        i = min(int(np.searchsorted(arc, s)), len(road) - 1)
        heading = math.atan2(tang[i, 1], tang[i, 0])
        for side in (-1, 1):
            depth = rng.uniform(3, 7)
            setback = 7.0 + rng.uniform(0, 6) + depth
            x, y = road[i] + side * setback * normal[i]
            h = rng.uniform(5, 20)
            c = scenes.jitter_color(rng, palettes[int(rng.integers(len(palettes)))])
            tex = str(rng.choice(["bricks", "stripes", "checker", "noise"]))
            objects.append(scenes.box((float(x), float(y), -h / 2), (rng.uniform(3, 6), depth, h / 2),
                                      scenes.material(tex, c, tuple(0.6 * v for v in c), rng.uniform(0.6, 1.5)),
                                      scenes.BUILDING, yaw=heading))
            if rng.uniform() < 0.3:  # a lamp post or a tree at the kerb
                x, y = road[i] + side * rng.uniform(5.0, 6.0) * normal[i]
                post = scenes.material("stripes", (0.3, 0.3, 0.3), (0.6, 0.6, 0.55), 0.5)
                objects.append(scenes.cylinder(float(x), float(y), 0.15, 5.0, post, scenes.POST))
        s += rng.uniform(9, 14)
    light = scenes.lighting("day", rng)
    # Far buildings are hidden by fog and not drawn: large loops stay fast to render.
    light.update(fog_density=0.02, max_distance=160.0)
    return {"objects": objects, "lighting": light}, road


def drive(road: np.ndarray, frames: int, speed: float, rng: np.random.Generator) -> np.ndarray:
    """Car poses (frames x 7, NED) along the road's right lane at about `speed` m/frame."""
    tang = tangents(road)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    lane = road - 1.8 * normal
    closed = np.concatenate([lane, lane[:1]])
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    v = speed * (1 + 0.15 * np.sin(np.arange(frames) / rng.uniform(40, 80) + rng.uniform(0, 6)))
    s = (rng.uniform(0, arc[-1]) + np.concatenate([[0], np.cumsum(v[:-1])])) % arc[-1]
    pos = np.stack([np.interp(s, arc, closed[:, k]) for k in range(2)], axis=1)
    ahead = np.stack([np.interp((s + 2.0) % arc[-1], arc, closed[:, k]) for k in range(2)], axis=1)
    yaw = np.unwrap(np.arctan2(ahead[:, 1] - pos[:, 1], ahead[:, 0] - pos[:, 0]))
    pitch = 0.01 * np.sin(np.arange(frames) / 7.0)
    roll = 0.005 * np.sin(np.arange(frames) / 5.0)
    q = quaternion_from_euler(yaw, pitch, roll)
    z = np.full((frames, 1), -1.65)
    return np.concatenate([pos, z, q], axis=1)


def _matrix(pose: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = quat_to_matrix(pose[3:]), pose[:3]
    return m


def ned_to_kitti(poses: np.ndarray) -> np.ndarray:
    """NED camera-to-world poses (N x 7) to KITTI's (N x 12): relative to the first frame, in
    the camera frame (x right, y down, z forward)."""
    first = np.linalg.inv(_matrix(poses[0]))
    conv = np.eye(4)
    conv[:3, :3] = A
    out = []
    for p in poses:
        rel = first @ _matrix(p)
        out.append((np.linalg.inv(conv) @ rel @ conv)[:3].reshape(-1))
    return np.array(out)


def calib_text(h: int, w: int) -> str:
    fx = w / 2.0
    cx, cy = w / 2.0, h / 2.0
    lines = []
    for name, baseline in (("P0", 0.0), ("P1", -0.54), ("P2", 0.0), ("P3", -0.54)):
        p = [fx, 0, cx, fx * baseline, 0, fx, cy, 0, 0, 0, 1, 0]
        lines.append(f"{name}: " + " ".join(f"{v:.12e}" for v in p))
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]))
    return "\n".join(lines) + "\n"


def write_kitti(out: Path, spec: KittiSpec, *, num_threads: int = 0, progress: bool = True) -> Path:
    """Writes the odometry set under `out`; returns `out`."""
    if spec.sequences < 1 or spec.frames < 2 or spec.speed <= 0:
        raise ValueError("need at least 1 sequence, 2 frames and a positive speed")
    out = Path(out)
    (out / "poses").mkdir(parents=True, exist_ok=True)
    # The car's speed varies by +-15 %: at its slowest, 09 and 10 still cover long_m.
    long_frames = math.ceil(spec.long_m / (0.85 * spec.speed)) + 1
    lengths = [max(spec.frames, long_frames) if seq in (9, 10) else spec.frames for seq in range(spec.sequences)]
    bar = Progress(sum(lengths), progress, f"compass.synth kitti -> {out}")
    h, w = spec.size
    for seq, frames in enumerate(lengths):
        folder = out / "sequences" / f"{seq:02d}"
        if (folder / "times.txt").is_file():  # written last: the sequence is complete
            bar.update(frames)
            continue
        scene, road = city(spec.seed, seq, loop_m=max(600.0, 0.7 * frames * spec.speed))
        poses = drive(road, frames, spec.speed, np.random.default_rng(seed_of(spec.seed, "car", seq)))
        rows = [list(map(float, p)) for p in poses]
        scene_json = json.dumps(scene, separators=(",", ":"))
        for start in range(0, frames, CHUNK):
            end = min(start + CHUNK, frames)
            _loader.synth_write_frames(scene_json, rows, spec.size, folder, layout="kitti",
                                       start=start, end=end, num_threads=num_threads)
            bar.update(end - start)
        write_text_atomic(folder / "calib.txt", calib_text(h, w))
        kitti = ned_to_kitti(poses)
        write_text_atomic(out / "poses" / f"{seq:02d}.txt", "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in kitti))
        write_text_atomic(folder / "times.txt", "".join(f"{0.1 * t:.6e}\n" for t in range(frames)))
    bar.close()
    write_json_atomic(out / MARKER, {"set": "kitti", **asdict(spec)})
    return out
