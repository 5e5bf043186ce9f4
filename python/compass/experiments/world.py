"""The world the evidence experiments run on (version 2), fixed before any method was run on it.

It is built so that the paper's mechanism can operate, and so that each test can be told apart
from the others:

- Appearance families (:mod:`compass.synth.families`: light, fog, ground, cone colours) are drawn
  per trajectory. The pretraining world renders every built-in environment and unlabelled race
  tracks once in each of four families (day, desert, night, dusk); the labelled racing tracks
  are all of one (day).
- Three test splits, each of whole new tracks: (a) **primary**, the labelled family on new
  tracks (the paper's "unseen tracks"); (b) dusk, a family present in pretraining and in no
  labelled track (what unlabelled data could transfer); (c) storm, a family in neither
  (robustness). Validation tracks for (a) and (b), disjoint from every test track.
- The pretraining world holds at least ten times the labelled frames (:meth:`EvidenceWorld.check`).

``world_seed`` draws another world of the same spec (scenes, tracks, paths, drives); in the
evidence experiments a world seed is the experimental unit. A change of any field is a new
world: bump ``version``. :meth:`EvidenceWorld.digest` covers the spec and the generator's version,
and every result row also names a digest of the data as written (:func:`data_digest`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from compass.synth.families import GENERATOR_VERSION, FamilyWorldSpec
from compass.synth.racing import RacingSpec
from compass.utils.files import write_text_atomic

__all__ = ["EVIDENCE_WORLDS", "SPLITS", "EvidenceWorld", "data_digest"]

# The test splits: (test part, validation part or None, what it measures).
SPLITS = {
    "a": ("test_a", "val_a", "the labelled appearance on new tracks (primary)"),
    "b": ("test_b", "val_b", "an appearance in pretraining and in no labelled track"),
    "c": ("test_c", None, "an appearance in neither (robustness)"),
}


def _roles(train: int, val_a: int, test_a: int, val_b: int, test_b: int, test_c: int) -> tuple[str, ...]:
    return (("train:day",) * train + ("val_a:day",) * val_a + ("test_a:day",) * test_a + ("val_b:dusk",) * val_b
            + ("test_b:dusk",) * test_b + ("test_c:storm",) * test_c)


@dataclass(frozen=True)
class EvidenceWorld:
    """The pretraining world, the racing set and the label regimes of the evidence experiments
    (``world_seed`` is not part of the spec: it picks a world of it)."""

    version: int
    pretrain: FamilyWorldSpec
    racing: RacingSpec
    regimes: tuple[float, ...] = (0.05, 0.2, 1.0)
    generator: str = GENERATOR_VERSION

    def digest(self) -> str:
        """A short hash of the spec and the generator's version (without the world seed)."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]

    def for_seed(self, world_seed: int) -> tuple[FamilyWorldSpec, RacingSpec]:
        """The pretraining world and the racing set of `world_seed`."""
        return replace(self.pretrain, seed=world_seed), replace(self.racing, seed=world_seed)

    def families_of(self, part: str) -> set[str]:
        return {r.split(":")[1] for r in self.racing.roles if r.split(":")[0] == part}

    def pretraining_frames(self) -> int:
        return len(self.pretrain.envs) * len(self.pretrain.families) * self.pretrain.frames

    def labelled_frames(self) -> int:
        """Labelled racing frames at 100 % of the training clips."""
        return len(self.racing.parts()["train"]) * self.racing.runs * self.racing.frames

    def check(self) -> None:
        """Raises ValueError when the world breaks its own rules: pretraining at least ten times
        the labelled frames; the labels of families that pretraining has; split (b) of a family
        in pretraining and in no labelled track; split (c) of a family in neither; every part
        present."""
        parts = self.racing.parts()
        missing = [p for p in ("train", "val_a", "test_a", "val_b", "test_b", "test_c") if p not in parts]
        if missing:
            raise ValueError(f"the racing set has no track for {missing}")
        ratio = self.pretraining_frames() / self.labelled_frames()
        if ratio < 10:
            raise ValueError(f"pretraining frames are {ratio:.1f} times the labelled frames, not at least 10")
        pre, labelled = set(self.pretrain.families), self.families_of("train")
        if not labelled <= pre or self.families_of("val_a") | self.families_of("test_a") != labelled:
            raise ValueError("split (a) and its validation must have the labelled families, which pretraining has")
        b = self.families_of("test_b") | self.families_of("val_b")
        if not b <= pre or b & labelled:
            raise ValueError("split (b) must be of families pretraining has and no labelled track has")
        if self.families_of("test_c") & (pre | labelled):
            raise ValueError("split (c) must be of a family neither pretraining nor the labels have")

    def describe(self, world_seed: int | None = None) -> str:
        """One paragraph for a results header."""
        p, r = self.pretrain, self.racing
        parts = r.parts()
        seed = "" if world_seed is None else f", world seed {world_seed}"
        counts = ", ".join(f"{len(parts[k])} {k}" for k in ("train", "val_a", "test_a", "val_b", "test_b", "test_c"))
        return (f"evidence world v{self.version} (spec {self.digest()}{seed}, generator {self.generator}): pretraining on "
                f"{self.pretraining_frames()} frames ({len(p.envs)} environments, race tracks among them, x "
                f"{len(p.families)} appearance families ({', '.join(p.families)}) x {p.frames} frames, "
                f"{p.size[1]}x{p.size[0]}); racing tracks of {r.runs} run(s) x {r.frames} frames at {r.size[1]}x{r.size[0]}: "
                f"{counts} (labelled family {', '.join(sorted(self.families_of('train')))}; split (b) "
                f"{', '.join(sorted(self.families_of('test_b')))}; split (c) {', '.join(sorted(self.families_of('test_c')))}); "
                f"{self.labelled_frames()} labelled frames at 100 % ({self.pretraining_frames() / self.labelled_frames():.1f}x "
                "less than pretraining); label regimes " + ", ".join(f"{100 * f:g} %" for f in self.regimes))


def data_digest(root: Path) -> str:
    """A short hash of every file under `root` (paths and bytes), kept in ``ROOT/data-digest.txt``
    once computed: what a result row names as the data it was computed on."""
    root = Path(root)
    cached = root / "data-digest.txt"
    if cached.is_file():
        return cached.read_text().strip()
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.name != cached.name):
        h.update(str(path.relative_to(root)).encode() + b"\0")
        h.update(path.read_bytes())
    digest = h.hexdigest()[:12]
    write_text_atomic(cached, digest + "\n")
    return digest


EVIDENCE_WORLDS = {
    "full": EvidenceWorld(
        version=2,
        pretrain=FamilyWorldSpec(frames=200, size=(96, 128)),
        racing=RacingSpec(tracks=19, runs=1, frames=120, size=(64, 64), roles=_roles(6, 2, 3, 2, 3, 3)),
    ),
    # The test suite's: every part present, tiny.
    "quick": EvidenceWorld(
        version=2,
        pretrain=FamilyWorldSpec(envs=("rooms", "city", "track"), families=("day", "dusk"), frames=60, size=(32, 40)),
        racing=RacingSpec(tracks=8, runs=1, frames=12, size=(32, 32), roles=_roles(3, 1, 1, 1, 1, 1)),
        regimes=(0.2, 1.0),
    ),
}
