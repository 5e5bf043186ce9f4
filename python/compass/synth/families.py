"""Appearance families, and a pretraining world whose trajectories are drawn from them.

A family fixes what a scene looks like apart from its layout: the light (sun, ambient, sky),
the fog, the ground of a race track and the colours of its cones. The evidence experiments
(``compass.experiments.world``) need them to build the situation the paper's argument is about:
broad unlabelled data that covers an appearance the few labels do not. Their pretraining world
(:func:`write_family_world`) renders every environment of the built-in world, plus unlabelled
race tracks, once in each of its families; the labelled racing tracks
(``compass.synth.racing`` with ``roles``) come from a narrow subset, and the test tracks from a
family of the labels, one of pretraining only, and one of neither.

The world is written in TartanAir's layout (``ROOT/ENV/{Easy,Hard}/PXXX/``, RGB, depth, flow,
segmentation, poses), so pretraining reads it as it reads TartanAir itself.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from compass import _loader
from compass.synth import paths, scenes
from compass.synth.common import MARKER, Progress, seed_of, write_text_atomic

__all__ = ["FAMILIES", "GENERATOR_VERSION", "Family", "FamilyWorldSpec", "write_family_world"]

# Bumped whenever what a family or the family world's writer draws changes: a result names it.
GENERATOR_VERSION = "families-1"

Json = dict[str, Any]
Material = tuple[str, tuple[float, float, float], tuple[float, float, float]]

# Cone colours. The labelled family's are the racing set's own; dusk's and storm's share none.
DAY_CONES = ((0.95, 0.45, 0.05), (0.1, 0.3, 0.9), (0.95, 0.9, 0.1), (0.9, 0.1, 0.1), (0.95, 0.95, 0.95), (0.1, 0.7, 0.2))
DUSK_CONES = ((0.7, 0.2, 0.8), (0.1, 0.85, 0.85), (0.55, 0.35, 0.15), (0.95, 0.6, 0.7), (0.4, 0.9, 0.3), (0.2, 0.2, 0.5))
STORM_CONES = ((0.45, 0.0, 0.2), (0.0, 0.45, 0.4), (0.75, 0.75, 0.0), (0.35, 0.15, 0.6), (0.85, 0.35, 0.55),
               (0.55, 0.55, 0.55))


def _storm(rng: np.random.Generator) -> Json:
    """Low grey-green light and dense fog: no environment of the built-in world uses it."""
    az, elev = rng.uniform(0, 2 * math.pi), rng.uniform(0.6, 1.2)
    return dict(sun_dir=[math.cos(az) * math.cos(elev), math.sin(az) * math.cos(elev), -math.sin(elev)],
                sun_color=[0.45, 0.5, 0.45], ambient=[0.3, 0.34, 0.3], sky_top=[0.3, 0.34, 0.32],
                sky_horizon=[0.5, 0.55, 0.5], fog_color=[0.5, 0.55, 0.5], fog_density=0.07)


@dataclass(frozen=True)
class Family:
    """One appearance: `light` draws the scene's lighting; `grounds` are a race track's ground
    materials (texture, colour, second colour), one per track by its index; `cones` its cone
    colours."""

    name: str
    light: Callable[[np.random.Generator], Json]
    grounds: tuple[Material, ...]
    cones: tuple[tuple[float, float, float], ...]

    def ground(self, k: int) -> Material:
        return self.grounds[k % len(self.grounds)]


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("day", lambda rng: scenes.lighting("day", rng),
           (("noise", (0.3, 0.5, 0.2), (0.4, 0.45, 0.25)), ("checker", (0.45, 0.45, 0.42), (0.38, 0.38, 0.36)),
            ("stripes", (0.25, 0.45, 0.2), (0.3, 0.5, 0.22))), DAY_CONES),
    Family("desert", lambda rng: scenes.lighting("desert", rng),
           (("noise", (0.6, 0.5, 0.35), (0.5, 0.42, 0.3)), ("stripes", (0.7, 0.55, 0.38), (0.6, 0.48, 0.32))),
           DAY_CONES),
    Family("night", lambda rng: scenes.lighting("night", rng),
           (("noise", (0.22, 0.22, 0.24), (0.35, 0.35, 0.37)), ("checker", (0.3, 0.3, 0.32), (0.2, 0.2, 0.22))),
           DAY_CONES),
    Family("dusk", lambda rng: scenes.lighting("dusk", rng),
           (("checker", (0.35, 0.3, 0.45), (0.5, 0.42, 0.55)), ("noise", (0.4, 0.3, 0.4), (0.3, 0.25, 0.35))),
           DUSK_CONES),
    Family("storm", _storm,
           (("bricks", (0.5, 0.3, 0.28), (0.35, 0.22, 0.2)), ("bricks", (0.4, 0.38, 0.3), (0.3, 0.28, 0.22))),
           STORM_CONES),
)}

TRACK = "track"  # the family world's unlabelled race tracks, an environment beside the built-in ones
TRACK_HEIGHT = 1.1  # m, the racing car's camera
TRACK_JITTER = 0.6  # m; the lane is 1.6 m from the border cones


@dataclass(frozen=True)
class FamilyWorldSpec:
    """A pretraining world: every environment of `envs` (the built-in world's, and ``track``
    for unlabelled race tracks) rendered once in each family of `families`, `frames` frames a
    trajectory at `size` (H, W). Trajectory j of an environment has family j and alternates
    between the Easy and Hard camera styles."""

    envs: tuple[str, ...] = (*scenes.ENVIRONMENTS, TRACK)
    families: tuple[str, ...] = ("day", "desert", "night", "dusk")
    frames: int = 200
    size: tuple[int, int] = (96, 128)
    seed: int = 0
    generator: str = GENERATOR_VERSION

    def validate(self) -> None:
        unknown = [e for e in self.envs if e != TRACK and e not in scenes.ENVIRONMENTS]
        unknown += [f for f in self.families if f not in FAMILIES]
        if unknown:
            raise ValueError(f"unknown environment(s) or families {unknown} (environments: "
                             f"{', '.join([*scenes.ENVIRONMENTS, TRACK])}; families: {', '.join(FAMILIES)})")
        if self.frames < 2 or not self.families or min(self.size) < 8:
            raise ValueError("need at least 2 frames, 1 family and images of at least 8x8")

    def trajectories(self) -> list[tuple[str, str, int, str]]:
        """(environment, difficulty, index within it, family) of every trajectory."""
        out = []
        for i, env in enumerate(self.envs):
            count = {"Easy": 0, "Hard": 0}
            for j, family in enumerate(self.families):
                difficulty = ("Easy", "Hard")[(i + j) % 2]
                out.append((env, difficulty, count[difficulty], family))
                count[difficulty] += 1
        return out


def _scene_and_route(env_name: str, family: Family, seed: int, j: int) -> tuple[Json, np.ndarray, float, float, bool]:
    """The scene (lighting from `family`), route, camera height, jitter and closedness of
    trajectory `j` of `env_name`."""
    if env_name == TRACK:
        from compass.synth.racing import HALF_WIDTH, track

        scene, centre = track(j, seed_of(seed, "pretraining-track"), family=family)
        tang = np.gradient(centre, axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        lane = centre + HALF_WIDTH / 2 * np.stack([-tang[:, 1], tang[:, 0]], axis=1)
        return scene, lane[::20], TRACK_HEIGHT, TRACK_JITTER, True
    env = scenes.build(env_name, seed_of(seed, env_name))
    scene = dict(env.scene)
    light = family.light(np.random.default_rng(seed_of(seed, env_name, "light", j)))
    if scene["lighting"].get("shadows") is False:  # indoor scenes keep their ceiling's shade
        light["shadows"] = False
    scene["lighting"] = light
    return scene, env.route, env.height, env.jitter, env.closed


def write_family_world(out: Path, spec: FamilyWorldSpec, *, num_threads: int = 0, progress: bool = True) -> Path:
    """Writes `spec` under `out` (TartanAir layout) and returns `out`; a trajectory whose
    ``pose_left.txt`` exists is complete and skipped, so an interrupted call resumes."""
    spec.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = spec.trajectories()
    bar = Progress(len(jobs) * spec.frames, progress, f"compass.synth family world -> {out}")
    for env_name, difficulty, k, family_name in jobs:
        folder = out / env_name / difficulty / f"P{k:03d}"
        if (folder / "pose_left.txt").is_file():
            bar.update(spec.frames)
            continue
        j = spec.families.index(family_name)
        scene, route, height, jitter, closed = _scene_and_route(env_name, FAMILIES[family_name], spec.seed, j)
        rng = np.random.default_rng(seed_of(spec.seed, env_name, difficulty, k, "path"))
        poses = paths.camera_path(route, height, spec.frames, paths.STYLES[difficulty], rng, jitter, closed)
        folder.mkdir(parents=True, exist_ok=True)
        scene_json = json.dumps(scene, separators=(",", ":"))
        rows = [list(map(float, p)) for p in poses]
        for start in range(0, spec.frames, 16):
            end = min(start + 16, spec.frames)
            _loader.synth_write_frames(scene_json, rows, spec.size, folder, start=start, end=end,
                                       num_threads=num_threads)
            bar.update(end - start)
        write_text_atomic(folder / "family.txt", family_name + "\n")
        write_text_atomic(folder / "pose_left.txt", "".join(" ".join(f"{v:.9g}" for v in p) + "\n" for p in poses))
    bar.close()
    write_text_atomic(out / MARKER, json.dumps({"set": "family-world", **asdict(spec)}, indent=1) + "\n")
    return out
