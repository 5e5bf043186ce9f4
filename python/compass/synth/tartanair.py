"""Writes the built-in world in TartanAir's layout: ``ROOT/ENV/{Easy,Hard}/PXXX/``."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from compass import _loader
from compass.synth import paths, scenes
from compass.synth.common import MARKER, Progress, seed_of, write_text_atomic

__all__ = ["TartanAirSpec", "default_dataset", "default_root", "write_tartanair"]

# Frames rendered per call into the native writer: the unit of progress.
CHUNK = 16


@dataclass(frozen=True)
class TartanAirSpec:
    """What to generate.

    Attributes:
        envs: Environment recipes (``compass.synth.scenes.ENVIRONMENTS``).
        difficulties: ``Easy`` (slower, gentle turns) and/or ``Hard`` (faster, more rotation).
        trajectories: Trajectories per environment and difficulty.
        frames: Frames per trajectory.
        size: (height, width) of the images.
        seed: Seed of scenes and paths: the same seed writes byte-identical files.
    """

    envs: tuple[str, ...] = tuple(scenes.ENVIRONMENTS)
    difficulties: tuple[str, ...] = ("Easy", "Hard")
    trajectories: int = 1
    frames: int = 100
    size: tuple[int, int] = (240, 320)
    seed: int = 0
    version: int = field(default=1)

    def validate(self) -> None:
        unknown = [e for e in self.envs if e not in scenes.ENVIRONMENTS]
        if unknown:
            raise ValueError(f"unknown environment(s) {unknown} (known: {', '.join(scenes.ENVIRONMENTS)})")
        bad = [d for d in self.difficulties if d not in paths.STYLES]
        if bad:
            raise ValueError(f"unknown difficulty {bad} (Easy, Hard)")
        if self.frames < 2 or self.trajectories < 1 or min(self.size) < 8:
            raise ValueError("need at least 2 frames, 1 trajectory and images of at least 8x8")


def write_tartanair(
    out: Path, spec: TartanAirSpec, *, num_threads: int = 0, progress: bool = True
) -> Path:
    """Generates `spec` under `out` and returns `out`.

    Files are written per trajectory; a trajectory whose ``pose_left.txt`` exists is complete
    (it is written last, atomically) and is skipped when the same spec runs again, so an
    interrupted run resumes. ``synth-complete.json`` marks the whole set.

    Raises:
        ValueError: For an unknown environment or difficulty, or too few frames.
    """
    spec.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (env, difficulty, k)
        for env in spec.envs
        for difficulty in spec.difficulties
        for k in range(spec.trajectories)
    ]
    total = len(jobs) * spec.frames
    bar = Progress(total, progress, f"compass.synth tartanair -> {out}")
    for env_name, difficulty, k in jobs:
        env = scenes.build(env_name, seed_of(spec.seed, env_name))
        rng = np.random.default_rng(seed_of(spec.seed, env_name, difficulty, k))
        poses = paths.camera_path(
            env.route, env.height, spec.frames, paths.STYLES[difficulty], rng, env.jitter, env.closed
        )
        folder = out / env_name / difficulty / f"P{k:03d}"
        if (folder / "pose_left.txt").is_file():
            bar.update(spec.frames)
            continue
        folder.mkdir(parents=True, exist_ok=True)
        scene_json = env.scene_json()
        pose_rows = [list(map(float, p)) for p in poses]
        for start in range(0, spec.frames, CHUNK):
            end = min(start + CHUNK, spec.frames)
            _loader.synth_write_frames(
                scene_json, pose_rows, spec.size, folder, start=start, end=end, num_threads=num_threads
            )
            bar.update(end - start)
        lines = "".join(" ".join(f"{v:.9g}" for v in p) + "\n" for p in poses)
        write_text_atomic(folder / "pose_left.txt", lines)
    bar.close()
    write_text_atomic(out / MARKER, json.dumps(asdict(spec), indent=1) + "\n")
    return out


# The set that commands use when given no data path: small images, every environment, both
# difficulties. 8 x 2 x 150 frames of 160x120, about 0.7 GB.
DEFAULT_SPEC = TartanAirSpec(frames=150, size=(120, 160), seed=0)


def default_root() -> Path:
    """Where the default set lives: ``$COMPASS_DATA_DIR`` or ``~/.cache/compass``, then
    ``builtin-tartanair-v1``."""
    base = os.environ.get("COMPASS_DATA_DIR")
    root = Path(base) if base else Path.home() / ".cache" / "compass"
    return root / f"builtin-tartanair-v{DEFAULT_SPEC.version}"


def default_dataset(progress: bool = True, spec: TartanAirSpec = DEFAULT_SPEC) -> Path:
    """The default built-in set, generated on first use (with a progress bar) and reused."""
    root = default_root()
    marker = root / MARKER
    if marker.is_file() and json.loads(marker.read_text()) == json.loads(json.dumps(asdict(spec))):
        return root
    if marker.is_file():  # written by another spec: start again
        shutil.rmtree(root)
    return write_tartanair(root, spec, progress=progress)


def parse_envs(text: str | None) -> Sequence[str]:
    if not text or text == "all":
        return tuple(scenes.ENVIRONMENTS)
    return tuple(e.strip() for e in text.split(",") if e.strip())
