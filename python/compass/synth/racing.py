"""The racing set: closed two-lane tracks bordered by coloured cones, in the reference car-racing
annotation format (docs/reference.md, section 6.1).

Nine track environments. A car camera is driven along one lane by a pure-pursuit controller
while a random steering perturbation pushes it off its line, so recoveries are in the data; the
label is the controller's steering, normalised to [0, 1] (0.5 straight, 0 full left, 1 full
right at +-``MAX_STEER`` rad). Written: ``images/<video>/NNNNNN.png``, the annotation files
``racing_{seen,unseen}_{train,val,test}_ann.json`` and a loader manifest, ``manifest.json``:

- seen: every track; the first 70 % of each run for training, the next 10 % for validation,
  the last 20 % for testing.
- unseen: whole tracks. The last two (7 and 8 of nine; the last one below five tracks) for
  testing, the one before them for validation, the others for training.

With ``heldout_appearance`` the test tracks of ``unseen`` are rendered at dusk (low warm sun,
dense fog) with a ground and cone palette no other track has: an appearance held out of
training and validation, and of the built-in pretraining world (whose environments use day,
night, desert and indoor light).

With ``roles`` (one ``part:family`` per track, ``compass.synth.families``) each track is
rendered in its family's appearance and every part gets its own annotation file,
``racing_PART_ann.json``; the ``unseen`` split is then the parts ``train``, ``val_a`` and
``test_a``. The evidence experiments' racing set is made this way.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from compass import _loader
from compass.geometry import quaternion_from_euler
from compass.synth import scenes
from compass.synth.appearance import FAMILIES, Family
from compass.synth.common import MARKER, Progress, manifest_entry, dense_loop, seed_of, tangents, wrap, write_json_atomic

__all__ = ["MAX_STEER", "RacingSpec", "write_racing"]

MAX_STEER = 0.6  # rad, steering that maps to 0 or 1
WHEELBASE = 2.5  # m
LOOKAHEAD = 4.0  # m
# The steering perturbation: an Ornstein-Uhlenbeck process (per-frame decay, step sigma in rad),
# strong enough that the car often leaves its line and the corrective command it needs is
# written in the image (its heading and offset against the cones).
PERTURB_DECAY = 0.9
PERTURB_SIGMA = 0.05
HALF_WIDTH = 3.2  # m, centre to the border cones; lanes are centred at +-HALF_WIDTH/2
TRACKS = 9
CHUNK = 32


@dataclass(frozen=True)
class RacingSpec:
    """What to generate: `runs` runs of `frames` frames per track, images of `size` (H, W)."""

    tracks: int = TRACKS
    runs: int = 2
    frames: int = 200
    size: tuple[int, int] = (120, 160)
    seed: int = 0
    heldout_appearance: bool = False
    version: int = 3
    roles: tuple[str, ...] = ()  # "part:family" per track (below); empty: the nine-track layout above

    def parts(self) -> dict[str, list[int]]:
        """With `roles`: the tracks of each part (``train``, ``val_a``, ``test_a``, ...)."""
        out: dict[str, list[int]] = {}
        for k, role in enumerate(self.roles):
            out.setdefault(role.split(":")[0], []).append(k)
        return out

    def family_of(self, k: int) -> str | None:
        return self.roles[k].split(":")[1] if self.roles else None


def split_tracks(tracks: int) -> tuple[range, range, range]:
    """The tracks of the ``unseen`` split: training, validation, test."""
    test = 2 if tracks >= 5 else 1
    return range(tracks - test - 1), range(tracks - test - 1, tracks - test), range(tracks - test, tracks)


def track(k: int, seed: int, heldout: bool = False, family: Family | None = None) -> tuple[dict[str, Any], np.ndarray]:
    """Track environment `k`: its scene and centre line (dense closed curve); `heldout` renders
    it in the held-out appearance (dusk, fog, a palette of its own), a `family` in that
    family's light, ground and cone colours."""
    rng = np.random.default_rng(seed_of(seed, "track", k))
    wobble = [(2, rng.uniform(0.05, 0.2), rng.uniform(0, 6.3)), (3, rng.uniform(0.0, 0.12), rng.uniform(0, 6.3))]
    centre = dense_loop(rng.uniform(22, 32), wobble)
    tang = tangents(centre)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    palette = [(0.95, 0.45, 0.05), (0.1, 0.3, 0.9), (0.95, 0.9, 0.1), (0.9, 0.1, 0.1), (0.95, 0.95, 0.95), (0.1, 0.7, 0.2)]
    if family is not None:
        palette = list(family.cones)
    elif heldout:
        palette = [(0.7, 0.2, 0.8), (0.1, 0.85, 0.85), (0.55, 0.35, 0.15), (0.95, 0.6, 0.7), (0.4, 0.9, 0.3), (0.2, 0.2, 0.5)]
    left, right, middle = (palette[i] for i in rng.permutation(len(palette))[:3])
    grounds = [("noise", (0.3, 0.5, 0.2), (0.4, 0.45, 0.25)), ("checker", (0.45, 0.45, 0.42), (0.38, 0.38, 0.36)),
               ("noise", (0.6, 0.5, 0.35), (0.5, 0.42, 0.3)), ("stripes", (0.25, 0.45, 0.2), (0.3, 0.5, 0.22))]
    g = family.ground(k) if family is not None else (
        ("checker", (0.35, 0.3, 0.45), (0.5, 0.42, 0.55)) if heldout else grounds[k % len(grounds)])
    objects: list[dict[str, Any]] = [scenes.ground(scenes.material(g[0], g[1], g[2], rng.uniform(0.8, 2.0)))]
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))])
    spacing = rng.uniform(2.0, 3.0)
    for s in np.arange(0, arc[-1], spacing):
        i = int(np.searchsorted(arc, s))
        i = min(i, len(centre) - 1)
        for side, colour in ((1, left), (-1, right)):
            x, y = centre[i] + side * HALF_WIDTH * normal[i]
            objects.append(scenes.cylinder(float(x), float(y), 0.16, 0.55,
                                           scenes.material("stripes", colour, (0.95, 0.95, 0.95), 0.25), scenes.POST))
    for s in np.arange(0, arc[-1], 2 * spacing):
        i = min(int(np.searchsorted(arc, s)), len(centre) - 1)
        x, y = centre[i]
        objects.append(scenes.cylinder(float(x), float(y), 0.12, 0.4, scenes.material("solid", middle), scenes.POST))
    # Distractors outside the track: billboards, tyre stacks, stands, fences.
    for _ in range(int(rng.integers(10, 18))):
        i = int(rng.integers(len(centre)))
        side = rng.choice([-1, 1])
        dist = HALF_WIDTH + rng.uniform(3, 12)
        x, y = centre[i] + side * dist * normal[i]
        heading = math.atan2(tang[i, 1], tang[i, 0])
        kind = rng.integers(4)
        colour = scenes.jitter_color(rng, palette[int(rng.integers(len(palette)))], 0.15)
        if kind == 0:  # billboard facing the track
            objects.append(scenes.box((float(x), float(y), -2.0), (1.8, 0.1, 1.0),
                                      scenes.material("checker", colour, (0.1, 0.1, 0.1), 0.6), scenes.WALL, yaw=heading))
        elif kind == 1:  # tyre stack
            for level in range(3):
                objects.append(scenes.cylinder(float(x), float(y), 0.4, 0.3,
                                               scenes.material("stripes", (0.08, 0.08, 0.08), (0.3, 0.3, 0.3), 0.1),
                                               scenes.CRATE, z1=-0.3 * level))
        elif kind == 2:  # grandstand
            objects.append(scenes.box((float(x), float(y), -1.5), (4.0, 1.5, 1.5),
                                      scenes.material("stripes", colour, (0.7, 0.7, 0.7), 0.5), scenes.BUILDING, yaw=heading))
        else:  # fence
            objects.append(scenes.box((float(x), float(y), -0.6), (5.0, 0.05, 0.6),
                                      scenes.material("checker", (0.7, 0.7, 0.72), (0.4, 0.4, 0.45), 0.3), scenes.WALL, yaw=heading))
    light = family.light(rng) if family is not None else scenes.lighting("dusk" if heldout else "day" if k % 3 else "desert", rng)
    return {"objects": objects, "lighting": light}, centre


def drive(centre: np.ndarray, frames: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Drives one lane, in either direction round the track: camera poses (frames x 7, NED) and
    normalised steering labels."""
    if rng.random() < 0.5:  # clockwise or anticlockwise: left and right turns both occur
        centre = centre[::-1].copy()
    tang = tangents(centre)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    lane = centre + rng.choice([-1.0, 1.0]) * HALF_WIDTH / 2 * normal
    seg = np.linalg.norm(np.diff(np.concatenate([lane, lane[:1]]), axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(seg)])
    total = arc[-1]
    i0 = int(rng.integers(len(lane)))
    x, y = lane[i0]
    yaw = math.atan2(tang[i0, 1], tang[i0, 0])
    speed = rng.uniform(0.4, 0.6)  # m per frame
    noise = 0.0
    poses, labels = [], []
    for _ in range(frames):
        near = int(np.argmin(np.sum((lane - (x, y)) ** 2, axis=1)))
        target_s = (arc[near] + LOOKAHEAD) % total
        j = min(int(np.searchsorted(arc, target_s)), len(lane) - 1)
        tx, ty = lane[j]
        alpha = float(wrap(math.atan2(ty - y, tx - x) - yaw))
        pursuit = math.atan2(2 * WHEELBASE * math.sin(alpha), LOOKAHEAD)
        # The perturbation (an Ornstein-Uhlenbeck process) is what the car does on top of the
        # controller; the label is the controller's corrective command.
        noise = PERTURB_DECAY * noise + rng.normal(0, PERTURB_SIGMA)
        applied = float(np.clip(pursuit + noise, -MAX_STEER, MAX_STEER))
        q = quaternion_from_euler(np.array(yaw), np.array(-0.04), np.array(0.0))
        poses.append([x, y, -1.1, *q])
        labels.append(0.5 + 0.5 * float(np.clip(pursuit / MAX_STEER, -1, 1)))
        x += speed * math.cos(yaw)
        y += speed * math.sin(yaw)
        yaw += speed / WHEELBASE * math.tan(applied)
    return np.array(poses), np.array(labels)


def write_racing(out: Path, spec: RacingSpec, *, num_threads: int = 0, progress: bool = True) -> Path:
    """Writes the racing set under `out`; returns `out`."""
    if spec.tracks < 3 or spec.frames < 2 or spec.runs < 1:
        raise ValueError("need at least 3 tracks (training, validation, test), 1 run and 2 frames")
    if spec.roles and (len(spec.roles) != spec.tracks or any(r.count(":") != 1 or r.split(":")[1] not in FAMILIES
                                                            for r in spec.roles)):
        raise ValueError(f"roles must be one 'part:family' per track ({spec.tracks}), families among "
                         f"{', '.join(FAMILIES)}; got {spec.roles}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bar = Progress(spec.tracks * spec.runs * spec.frames, progress, f"compass.synth racing -> {out}")
    videos: dict[str, list[dict[str, Any]]] = {}
    manifest: list[dict[str, Any]] = []
    train_tracks, val_tracks, test_tracks = (list(r) for r in split_tracks(spec.tracks))
    if spec.roles:  # the unseen split is the parts train, val_a and test_a
        parts = spec.parts()
        train_tracks, val_tracks, test_tracks = (parts.get(p, []) for p in ("train", "val_a", "test_a"))
    for k in range(spec.tracks):
        family = spec.family_of(k)
        scene, centre = track(k, spec.seed, heldout=spec.heldout_appearance and k in test_tracks,
                              family=FAMILIES[family] if family else None)
        scene_json = json.dumps(scene, separators=(",", ":"))
        for r in range(spec.runs):
            name = f"track{k}_run{r}"
            rng = np.random.default_rng(seed_of(spec.seed, "drive", k, r))
            poses, steering = drive(centre, spec.frames, rng)
            rows = [list(map(float, p)) for p in poses]
            folder = out / "images" / name
            for start in range(0, spec.frames, CHUNK):
                end = min(start + CHUNK, spec.frames)
                _loader.synth_write_frames(scene_json, rows, spec.size, folder, layout="rgb",
                                           start=start, end=end, num_threads=num_threads)
                bar.update(end - start)
            videos[name] = [
                {"timestamp": round(0.1 * t, 6), "img_rel_path": f"images/{name}/{t:06d}.png", "steering": float(s)}
                for t, s in enumerate(steering)
            ]
            manifest.append(manifest_entry(name, [f["img_rel_path"] for f in videos[name]], poses, spec.size, 0.1))
    bar.close()

    def ann(selected: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
        return {"type": "video", "ann": selected}

    def part(frames: list[dict[str, Any]], lo: float, hi: float) -> list[dict[str, Any]]:
        return frames[int(lo * len(frames)): int(hi * len(frames))]

    for name, (lo, hi) in (("train", (0.0, 0.7)), ("val", (0.7, 0.8)), ("test", (0.8, 1.0))):
        write_json_atomic(out / f"racing_seen_{name}_ann.json", ann({v: part(f, lo, hi) for v, f in videos.items()}))
    for name, tracks in (("train", train_tracks), ("val", val_tracks), ("test", test_tracks)):
        keep = {f"track{k}" for k in tracks}
        write_json_atomic(out / f"racing_unseen_{name}_ann.json",
                          ann({v: f for v, f in videos.items() if v.split("_")[0] in keep}))
    for role, members in spec.parts().items():
        keep = {f"track{k}" for k in members}
        write_json_atomic(out / f"racing_{role}_ann.json", ann({v: f for v, f in videos.items() if v.split("_")[0] in keep}))
    write_json_atomic(out / "manifest.json", {"version": 1, "trajectories": manifest})
    write_json_atomic(out / MARKER, {"set": "racing", **asdict(spec)})
    return out
