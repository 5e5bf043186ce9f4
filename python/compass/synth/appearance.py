"""Appearance families: what a scene looks like apart from its layout (the light: sun,
ambient, sky, fog; the ground of a race track; the colours of its cones). The family world
(:mod:`compass.synth.families`) renders its environments once in each; the racing set
(:mod:`compass.synth.racing` with ``roles``) draws its tracks from them. A change here changes
what is drawn: bump ``compass.synth.families.GENERATOR_VERSION``."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from compass.synth import scenes

__all__ = ["FAMILIES", "Family"]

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
