"""The drone set: a quadrotor flying through gates, in the reference drone annotation format
(docs/reference.md, section 6.2).

Gates vary in shape (square frames, rings), size, colour and texture, on a soccer field. A
pilot flies a spline through the gate centres, pursuing a point ahead on it and slowing down for
the turns it sees coming, with a smooth disturbance of its commands; the velocity command of frame t is what takes it to
frame t+1: body-frame (NED: x forward, y right, z down) linear velocity in m/s and yaw
rate in rad/s, ``vel = [vx, vy, vz, vyaw]`` at 10 Hz, inside the reference normalisation
ranges (vx [-1, 7], vy and vz [-3, 3], vyaw [-1, 1]). Written: ``images/<run>/NNNNNN.png``,
``poses/<run>.txt`` (TartanAir pose lines, the ground truth),
``drone_{train,val,test}_ann.json`` (whole flights: a fifth each for validation and test, at
least one each, the rest for training) and a loader manifest, ``manifest.json``.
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
from compass.synth.common import MARKER, Progress, manifest_entry, seed_of, write_json_atomic, write_text_atomic
from compass.synth.paths import _catmull_rom

__all__ = ["DT", "DroneSpec", "write_drone"]

DT = 0.1  # seconds between frames
CHUNK = 32


@dataclass(frozen=True)
class DroneSpec:
    """What to generate: `runs` flights of `frames` frames, images of `size` (H, W)."""

    runs: int = 10
    frames: int = 300
    size: tuple[int, int] = (120, 160)
    seed: int = 0
    version: int = 4


def gate_objects(centre: np.ndarray, heading: float, rng: np.random.Generator) -> list[dict[str, Any]]:
    """A gate at `centre` (x, y, z) facing along `heading`: a square frame or a ring."""
    palette = [(0.95, 0.4, 0.05), (0.9, 0.1, 0.1), (0.1, 0.3, 0.9), (0.95, 0.9, 0.1), (0.9, 0.9, 0.9), (0.6, 0.1, 0.8)]
    colour = palette[int(rng.integers(len(palette)))]
    texture = str(rng.choice(["solid", "stripes", "checker"]))
    mat = scenes.material(texture, colour, (0.1, 0.1, 0.1), rng.uniform(0.1, 0.3))
    size = rng.uniform(0.9, 1.6)  # inner half size, m
    bar = rng.uniform(0.08, 0.15)
    across = np.array([-math.sin(heading), math.cos(heading), 0.0])
    cx, cy, cz = centre
    out = []
    if rng.uniform() < 0.5:
        yaw = math.atan2(across[1], across[0])
        for dz in (-(size + bar), size + bar):  # top and bottom bars
            out.append(scenes.box((cx, cy, cz + dz), (size + 2 * bar, bar, bar), mat, scenes.POST, yaw=yaw))
        for side in (-1, 1):  # posts
            x, y, _ = centre + side * (size + bar) * across
            out.append(scenes.box((float(x), float(y), cz), (bar, bar, size + 2 * bar), mat, scenes.POST, yaw=yaw))
        # A stand down to the ground for gates in the air.
        for side in (-1, 1):
            x, y, _ = centre + side * (size + bar) * across
            out.append(scenes.cylinder(float(x), float(y), bar * 0.6, -(cz + size + bar), mat, scenes.PILLAR, z1=0.0))
    else:
        beads = 18
        for b in range(beads):
            a = 2 * math.pi * b / beads
            p = centre + (size + bar) * (math.cos(a) * across + math.sin(a) * np.array([0, 0, 1.0]))
            out.append(scenes.sphere((float(p[0]), float(p[1]), float(p[2])), bar * 1.6, mat, scenes.BALL))
        out.append(scenes.cylinder(float(cx), float(cy), bar * 0.6, -(cz + size + bar), mat, scenes.PILLAR, z1=0.0))
    return out


def course(seed: int, run: int) -> tuple[dict[str, Any], np.ndarray]:
    """The scene of one flight and the control points (gate centres) of its path."""
    rng = np.random.default_rng(seed_of(seed, "drone", run))
    gates = int(rng.integers(7, 11))
    t = np.linspace(0, 2 * math.pi, gates, endpoint=False) + rng.uniform(-0.15, 0.15, gates)
    rx, ry = rng.uniform(14, 22), rng.uniform(10, 16)
    # High enough that the largest gate (1.6 m + bar) clears the ground.
    centres = np.stack([rx * np.cos(t), ry * np.sin(t), -rng.uniform(2.2, 3.2, gates)], axis=1)
    objects: list[dict[str, Any]] = [scenes.ground(scenes.material("stripes", (0.2, 0.55, 0.2), (0.25, 0.62, 0.25), 6.0))]
    for i in range(gates):
        d = centres[(i + 1) % gates] - centres[i - 1]
        objects.extend(gate_objects(centres[i], math.atan2(d[1], d[0]), rng))
    # The field's edges: goals and a few trees well away from the course.
    for sx in (-1, 1):
        objects.append(scenes.box((sx * (rx + 12), 0.0, -1.2), (0.3, 3.6, 1.2),
                                  scenes.material("checker", (0.95, 0.95, 0.95), (0.7, 0.7, 0.7), 0.5), scenes.WALL))
    for _ in range(12):
        a = rng.uniform(0, 2 * math.pi)
        x, y = (rx + rng.uniform(15, 30)) * math.cos(a), (ry + rng.uniform(15, 30)) * math.sin(a)
        objects.append(scenes.cylinder(x, y, 0.3, 6.0, scenes.material("stripes", (0.35, 0.25, 0.15), (0.25, 0.17, 0.1), 0.15),
                                       scenes.TRUNK))
        objects.append(scenes.sphere((x, y, -6.5), 2.0, scenes.material("noise", (0.15, 0.4, 0.12), (0.25, 0.5, 0.15), 0.4), scenes.CANOPY))
    return {"objects": objects, "lighting": scenes.lighting("day", rng)}, centres


# The pilot: a pursuit controller towards a point LOOKAHEAD m ahead on the path through the
# gates, slowing down for the turn it sees coming (the bearing of the path SLOW_AHEAD m ahead),
# plus a smooth disturbance of each command (an Ornstein-Uhlenbeck process: per-frame decay,
# step sigma for vx, vy, vz, vyaw). The drone flies exactly the command, so the labels integrate
# to the poses; the command depends on what the camera sees (where the path and the next gates
# are) and on the recent motion (the disturbance is smooth, and three frames show it), not on
# hidden per-flight settings.
LOOKAHEAD = 3.0  # m
SLOW_AHEAD = 8.0  # m
TOP_SPEED = (4.8, 5.4)  # m/s on a straight, per flight
TURN_SLOWDOWN = 0.55  # share of the top speed given up for a turn of TURN_FULL or more
TURN_FULL = 0.8  # rad
GAINS = (1.2, 1.2, 1.5)  # lateral (1/s), vertical (1/s), heading (1/s)
DISTURB_DECAY = 0.9
DISTURB_SIGMA = (0.12, 0.1, 0.06, 0.03)
LIMITS = ((0.5, 6.5), (-2.5, 2.5), (-2.5, 2.5), (-0.9, 0.9))  # inside the reference ranges


def fly(centres: np.ndarray, frames: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Poses (frames x 7, NED) and velocity commands (frames x 4) of a flight through the gates:
    command t, flown for DT from pose t, gives pose t+1 exactly."""
    dense = _catmull_rom(centres, closed=True, samples_per_segment=200)
    if rng.random() < 0.5:  # either way round the course
        dense = dense[::-1].copy()
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    total = arc[-1]
    top = rng.uniform(*TOP_SPEED)
    i = int(rng.integers(len(dense)))
    pos = dense[i].copy()
    nxt = dense[(i + 5) % len(dense)]
    heading = math.atan2(nxt[1] - pos[1], nxt[0] - pos[0])
    disturb = np.zeros(4)
    poses, vel = [], []
    for _ in range(frames):
        # The nearest path point, searched near the last one (the path may come close to itself).
        window = (i + np.arange(-40, 200)) % len(dense)
        i = int(window[np.argmin(((dense[window] - pos) ** 2).sum(1))])
        s = arc[i]
        c, sn = math.cos(heading), math.sin(heading)

        def ahead(metres: float) -> np.ndarray:  # the path point `metres` ahead, yaw-only body frame
            d = dense[int(np.searchsorted(arc, (s + metres) % total)) % len(dense)] - pos
            return np.array([c * d[0] + sn * d[1], -sn * d[0] + c * d[1], d[2]])

        body, far = ahead(LOOKAHEAD), ahead(SLOW_AHEAD)
        turn = min(abs(math.atan2(far[1], far[0])) / TURN_FULL, 1.0)
        speed = top * (1 - TURN_SLOWDOWN * turn)
        command = np.array([speed, GAINS[0] * body[1], GAINS[1] * body[2], GAINS[2] * math.atan2(body[1], body[0])])
        disturb = DISTURB_DECAY * disturb + rng.normal(0, DISTURB_SIGMA)
        command = np.array([np.clip(v, lo, hi) for v, (lo, hi) in zip(command + disturb, LIMITS)])
        roll = float(np.clip(0.15 * command[3] * command[0], -0.3, 0.3))  # banking into turns
        q = quaternion_from_euler(np.array(heading), np.array(-0.08), np.array(roll))
        poses.append([*pos, *q])
        vel.append(command)
        pos = pos + quat_to_matrix(np.asarray(q)) @ command[:3] * DT
        heading += command[3] * DT
    return np.array(poses), np.array(vel)


def write_drone(out: Path, spec: DroneSpec, *, num_threads: int = 0, progress: bool = True) -> Path:
    """Writes the drone set under `out`; returns `out`."""
    if spec.runs < 3 or spec.frames < 2:
        raise ValueError("need at least 3 runs (training, validation, test) and 2 frames")
    out = Path(out)
    (out / "poses").mkdir(parents=True, exist_ok=True)
    bar = Progress(spec.runs * spec.frames, progress, f"compass.synth drone -> {out}")
    videos: dict[str, list[dict[str, Any]]] = {}
    manifest: list[dict[str, Any]] = []
    for r in range(spec.runs):
        name = f"run{r:02d}"
        scene, centres = course(spec.seed, r)
        poses, vel = fly(centres, spec.frames, np.random.default_rng(seed_of(spec.seed, "fly", r)))
        rows = [list(map(float, p)) for p in poses]
        scene_json = json.dumps(scene, separators=(",", ":"))
        for start in range(0, spec.frames, CHUNK):
            end = min(start + CHUNK, spec.frames)
            _loader.synth_write_frames(scene_json, rows, spec.size, out / "images" / name, layout="rgb",
                                       start=start, end=end, num_threads=num_threads)
            bar.update(end - start)
        write_text_atomic(out / "poses" / f"{name}.txt", "".join(" ".join(f"{v:.9g}" for v in p) + "\n" for p in poses))
        videos[name] = [
            {"timestamp": round(DT * t, 6), "img_rel_path": f"images/{name}/{t:06d}.png", "vel": [float(v) for v in vel[t]]}
            for t in range(spec.frames)
        ]
        manifest.append(manifest_entry(name, [f["img_rel_path"] for f in videos[name]], poses, spec.size, DT))
    bar.close()
    write_json_atomic(out / "manifest.json", {"version": 1, "trajectories": manifest})
    names = sorted(videos)
    held = max(1, round(0.2 * len(names)))
    n_train = len(names) - 2 * held
    for part, chosen in (("train", names[:n_train]), ("val", names[n_train:n_train + held]), ("test", names[n_train + held:])):
        write_json_atomic(out / f"drone_{part}_ann.json", {"type": "video", "ann": {v: videos[v] for v in chosen}})
    write_json_atomic(out / MARKER, {"set": "drone", **asdict(spec)})
    return out
