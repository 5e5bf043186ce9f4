"""The world the evidence experiments are run on, fixed before any pretrained method was run.

What it is for is the paper's setting at CPU scale: diverse pretraining data (every environment
of the built-in TartanAir-format world, both difficulties), a downstream task with few labels
(5 %, 20 % and 100 % of the racing training clips) and a downstream test domain whose
appearance no training data has (the racing set's test tracks at dusk, in fog, in a palette of
their own; the world's environments use day, night, desert and indoor light).

The pretraining world holds at least ten times the labelled downstream frames (checked by
:meth:`EvidenceWorld.check`). Its difficulty was set with Scratch alone, on training and
validation data (``python -m compass.experiments evidence-world``): the rule, stated first, was
that Scratch's validation error at 100 % of the labels lies between 20 % and 80 % of the
constant predictor's. A change of any field is a new world: bump ``version``; every result
records :meth:`EvidenceWorld.digest`.

``world_seed`` draws another random world from the same spec (scenes, paths, tracks, drives):
a finding is stated only where it holds on two world seeds.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, replace

from compass.synth.racing import RacingSpec, split_tracks
from compass.synth.tartanair import TartanAirSpec

__all__ = ["EVIDENCE_WORLDS", "EvidenceWorld"]


@dataclass(frozen=True)
class EvidenceWorld:
    """The pretraining world, the downstream set and the label regimes of the evidence
    experiments (``world_seed`` is not part of the spec: it picks a world of it)."""

    version: int
    pretrain: TartanAirSpec
    racing: RacingSpec
    regimes: tuple[float, ...] = (0.05, 0.2, 1.0)
    split: str = "unseen"

    def digest(self) -> str:
        """A short hash of the spec (without the world seed)."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]

    def for_seed(self, world_seed: int) -> tuple[TartanAirSpec, RacingSpec]:
        """The pretraining world and the racing set of `world_seed`."""
        return replace(self.pretrain, seed=world_seed), replace(self.racing, seed=world_seed)

    def pretraining_frames(self) -> int:
        p = self.pretrain
        return len(p.envs) * len(p.difficulties) * p.trajectories * p.frames

    def labelled_frames(self) -> int:
        """Labelled racing frames at 100 % of the training clips."""
        train, _, _ = split_tracks(self.racing.tracks)
        return len(train) * self.racing.runs * self.racing.frames

    def check(self) -> None:
        """Raises ValueError when the world breaks its own rules (pretraining data at least ten
        times the labelled downstream data; a held-out test appearance)."""
        ratio = self.pretraining_frames() / self.labelled_frames()
        if ratio < 10:
            raise ValueError(f"pretraining frames are {ratio:.1f} times the labelled frames, not at least 10")
        if not self.racing.heldout_appearance:
            raise ValueError("the racing test tracks must have the held-out appearance")

    def describe(self, world_seed: int | None = None) -> str:
        """One paragraph for a results header."""
        p, r = self.pretrain, self.racing
        train, val, test = split_tracks(r.tracks)
        seed = "" if world_seed is None else f", world seed {world_seed}"
        return (f"evidence world v{self.version} (spec {self.digest()}{seed}): pretraining on {self.pretraining_frames()} "
                f"frames ({len(p.envs)} environments x {len(p.difficulties)} difficulties x {p.trajectories} trajectories x "
                f"{p.frames} frames, {p.size[1]}x{p.size[0]}); racing with {len(train)} training, {len(val)} validation and "
                f"{len(test)} test tracks of {r.runs} run(s) x {r.frames} frames at {r.size[1]}x{r.size[0]}, the test tracks "
                f"in the held-out appearance; {self.labelled_frames()} labelled frames at 100 % "
                f"({self.pretraining_frames() / self.labelled_frames():.1f}x less than pretraining); label regimes "
                + ", ".join(f"{100 * f:g} %" for f in self.regimes))


EVIDENCE_WORLDS = {
    "full": EvidenceWorld(
        version=1,
        pretrain=TartanAirSpec(difficulties=("Easy", "Hard"), trajectories=2, frames=240, size=(96, 128)),
        racing=RacingSpec(tracks=9, runs=1, frames=120, size=(64, 64), heldout_appearance=True),
    ),
    # The test suite's: every part present, tiny.
    "quick": EvidenceWorld(
        version=1,
        pretrain=TartanAirSpec(envs=("rooms", "city", "forest"), difficulties=("Easy",), trajectories=1, frames=80,
                               size=(32, 40)),
        racing=RacingSpec(tracks=5, runs=1, frames=12, size=(32, 32), heldout_appearance=True),
        regimes=(0.2, 1.0),
    ),
}
