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
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from compass import _loader
from compass.synth import paths, scenes
from compass.synth.appearance import FAMILIES, Family, Json
from compass.synth.common import MARKER, Progress, seed_of, write_text_atomic
from compass.synth.racing import HALF_WIDTH, track

__all__ = ["FAMILIES", "GENERATOR_VERSION", "Family", "FamilyWorldSpec", "write_family_world"]

# Bumped whenever what a family (compass.synth.appearance) or the family world's writer draws changes:
# a result names it.
GENERATOR_VERSION = "families-1"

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
