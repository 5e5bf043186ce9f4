"""Environment recipes of the built-in world: layouts, palettes, textures, lighting and fog.

Each recipe builds, from a seed, a scene (the JSON the native renderer reads: primitives with
solid procedural materials, see ``rust/src/synth/scene.rs``) and a route for the camera.
Obstacles are placed at least ``clearance`` metres from the route, so camera paths that stay
within ``jitter`` of it never pass through geometry. World frame: NED (x north, y east, z
down): the ground is z = 0 and heights are negative z.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ENVIRONMENTS", "Environment", "build"]

Json = dict[str, Any]

# Segmentation ids by kind of object (as TartanAir's mesh ids, consistent within a scene).
GROUND, WALL, CEILING, BUILDING, TRUNK, CANOPY, ROCK, CRATE, PILLAR, BUSH, POST, SHELF, BALL = range(1, 14)


@dataclass
class Environment:
    """A built scene: its JSON for the renderer, the camera route and how to fly it."""

    name: str
    scene: Json
    route: np.ndarray
    closed: bool
    height: float
    clearance: float
    jitter: float
    objects: list[Json] = field(default_factory=list)

    def scene_json(self) -> str:
        return json.dumps(self.scene, separators=(",", ":"))


def material(texture: str, color: tuple[float, ...], color2: tuple[float, ...] = (0, 0, 0), scale: float = 1.0) -> Json:
    return {"texture": texture, "color": list(color), "color2": list(color2), "scale": scale}


def jitter_color(rng: np.random.Generator, color: tuple[float, ...], amount: float = 0.08) -> tuple[float, ...]:
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0, 1)) for c in color)


def lighting(kind: str, rng: np.random.Generator) -> Json:
    az = rng.uniform(0, 2 * math.pi)
    if kind == "day":
        elev = rng.uniform(0.5, 1.1)
        return dict(
            sun_dir=[math.cos(az) * math.cos(elev), math.sin(az) * math.cos(elev), -math.sin(elev)],
            sun_color=[0.95, 0.9, 0.82], ambient=[0.28, 0.3, 0.35],
            sky_top=[0.25, 0.45, 0.85], sky_horizon=[0.75, 0.82, 0.9],
            fog_color=[0.75, 0.8, 0.86], fog_density=0.008,
        )
    if kind == "night":
        return dict(
            sun_dir=[math.cos(az) * 0.6, math.sin(az) * 0.6, -0.8],
            sun_color=[0.35, 0.38, 0.5], ambient=[0.08, 0.09, 0.14],
            sky_top=[0.01, 0.01, 0.04], sky_horizon=[0.05, 0.06, 0.12],
            fog_color=[0.04, 0.05, 0.09], fog_density=0.03,
        )
    if kind == "indoor":
        return dict(
            sun_dir=[0.2, 0.3, -1.0], sun_color=[0.7, 0.65, 0.55], ambient=[0.35, 0.33, 0.3],
            sky_top=[0.5, 0.5, 0.5], sky_horizon=[0.6, 0.6, 0.6],
            fog_color=[0.4, 0.38, 0.35], fog_density=0.01, shadows=False,
        )
    if kind == "dusk":  # held out: no environment of the world and no training track uses it
        elev = rng.uniform(0.05, 0.2)
        return dict(
            sun_dir=[math.cos(az) * math.cos(elev), math.sin(az) * math.cos(elev), -math.sin(elev)],
            sun_color=[1.0, 0.55, 0.35], ambient=[0.2, 0.14, 0.22],
            sky_top=[0.2, 0.15, 0.4], sky_horizon=[0.95, 0.5, 0.35],
            fog_color=[0.6, 0.4, 0.45], fog_density=0.04,
        )
    # desert
    elev = rng.uniform(0.4, 0.8)
    return dict(
        sun_dir=[math.cos(az) * math.cos(elev), math.sin(az) * math.cos(elev), -math.sin(elev)],
        sun_color=[1.0, 0.88, 0.7], ambient=[0.3, 0.25, 0.22],
        sky_top=[0.35, 0.5, 0.8], sky_horizon=[0.9, 0.8, 0.65],
        fog_color=[0.85, 0.75, 0.6], fog_density=0.012,
    )


def loop_route(rng: np.random.Generator, rx: float, ry: float, points: int = 14) -> np.ndarray:
    """A closed, slightly irregular loop around the origin."""
    t = np.linspace(0, 2 * math.pi, points, endpoint=False)
    r = 1 + 0.15 * np.sin(3 * t + rng.uniform(0, 6.28))
    return np.stack([rx * r * np.cos(t), ry * r * np.sin(t)], axis=1)


def s_route(rng: np.random.Generator, length: float, amplitude: float, points: int = 12) -> np.ndarray:
    """An open S-curve along x."""
    x = np.linspace(0, length, points)
    return np.stack([x, amplitude * np.sin(x / length * 2 * math.pi + rng.uniform(0, 1))], axis=1)


def route_distance(route: np.ndarray, closed: bool, xy: np.ndarray) -> np.ndarray:
    """Distance from each point of `xy` (N, 2) to the route polyline."""
    pts = np.concatenate([route, route[:1]]) if closed else route
    a, b = pts[:-1], pts[1:]
    ab = b - a
    ap = xy[:, None, :] - a[None]
    t = np.clip((ap * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)[None], 0, 1)
    nearest = a[None] + t[..., None] * ab[None]
    distance: np.ndarray = np.linalg.norm(xy[:, None, :] - nearest, axis=-1).min(axis=1)
    return distance


def scatter(
    rng: np.random.Generator,
    env: Environment,
    count: int,
    extent: float,
    radius: Callable[[], float],
    make: Callable[[float, float, float], Json],
    min_spacing: float = 0.0,
) -> None:
    """Places up to `count` objects of footprint `radius()` in [-extent, extent]^2, away from the route."""
    placed: list[tuple[float, float, float]] = []
    attempts = 0
    while len(placed) < count and attempts < count * 30:
        attempts += 1
        x, y = rng.uniform(-extent, extent, size=2)
        r = radius()
        if route_distance(env.route, env.closed, np.array([[x, y]]))[0] < env.clearance + r:
            continue
        if any(math.hypot(x - px, y - py) < r + pr + min_spacing for px, py, pr in placed):
            continue
        placed.append((x, y, r))
        env.objects.append(make(x, y, r))


def ground(mat: Json) -> Json:
    return {"shape": {"type": "plane", "normal": [0, 0, -1], "offset": 0}, "material": mat, "id": GROUND}


def box(center: tuple[float, float, float], half: tuple[float, float, float], mat: Json, oid: int, yaw: float = 0.0) -> Json:
    return {"shape": {"type": "box", "center": list(center), "half": list(half), "yaw": yaw}, "material": mat, "id": oid}


def cylinder(x: float, y: float, r: float, height: float, mat: Json, oid: int, z1: float = 0.0) -> Json:
    return {"shape": {"type": "cylinder", "x": x, "y": y, "radius": r, "z0": z1 - height, "z1": z1}, "material": mat, "id": oid}


def sphere(center: tuple[float, float, float], r: float, mat: Json, oid: int) -> Json:
    return {"shape": {"type": "sphere", "center": list(center), "radius": r}, "material": mat, "id": oid}


# ----------------------------------------------------------------------------- recipes


def _city(rng: np.random.Generator, night: bool) -> Environment:
    route = loop_route(rng, rng.uniform(14, 20), rng.uniform(10, 16))
    env = Environment("city_night" if night else "city", {}, route, True, 1.6, 3.5, 1.2)
    env.objects.append(ground(material("noise", (0.22, 0.22, 0.24), (0.35, 0.35, 0.37), 0.6)))
    palettes = [(0.7, 0.45, 0.35), (0.65, 0.65, 0.7), (0.8, 0.75, 0.6), (0.45, 0.5, 0.6)]
    textures = ["bricks", "stripes", "checker", "noise"]

    def building(x: float, y: float, r: float) -> Json:
        h = rng.uniform(4, 14)
        c = jitter_color(rng, palettes[rng.integers(len(palettes))])
        tex = textures[rng.integers(len(textures))]
        mat = material(tex, c, tuple(0.6 * v for v in c), rng.uniform(0.6, 1.5))
        return box((x, y, -h / 2), (r * 0.7, r * 0.7, h / 2), mat, BUILDING, yaw=float(rng.uniform(-0.3, 0.3)))

    scatter(rng, env, 40, 32, lambda: rng.uniform(2.0, 4.0), building, 0.5)

    def post(x: float, y: float, r: float) -> Json:
        return cylinder(x, y, 0.12, 4.0, material("stripes", (0.2, 0.2, 0.2), (0.8, 0.7, 0.1), 0.5), POST)

    scatter(rng, env, 14, 24, lambda: 0.3, post)
    env.scene = {"objects": env.objects, "lighting": lighting("night" if night else "day", rng)}
    return env


def city(rng: np.random.Generator) -> Environment:
    return _city(rng, night=False)


def city_night(rng: np.random.Generator) -> Environment:
    return _city(rng, night=True)


def _forest(rng: np.random.Generator, winter: bool) -> Environment:
    route = loop_route(rng, rng.uniform(10, 16), rng.uniform(8, 13))
    env = Environment("forest_winter" if winter else "forest", {}, route, True, 1.8, 2.2, 0.8)
    g = material("noise", (0.85, 0.87, 0.9), (0.7, 0.72, 0.78), 0.8) if winter else material(
        "noise", (0.25, 0.4, 0.15), (0.35, 0.3, 0.18), 0.7
    )
    env.objects.append(ground(g))

    def tree(x: float, y: float, r: float) -> Json:
        h = rng.uniform(5, 10)
        trunk = material("stripes", jitter_color(rng, (0.35, 0.25, 0.15)), (0.25, 0.17, 0.1), 0.15)
        env.objects.append(
            sphere((x, y, -h), rng.uniform(1.2, 2.2), material(
                "noise", (0.9, 0.92, 0.95) if winter else jitter_color(rng, (0.15, 0.4, 0.12)),
                (0.7, 0.75, 0.8) if winter else (0.25, 0.5, 0.15), 0.4), CANOPY)
        )
        return cylinder(x, y, r, h, trunk, TRUNK)

    scatter(rng, env, 70, 26, lambda: rng.uniform(0.2, 0.45), tree, 1.0)
    env.scene = {"objects": env.objects, "lighting": lighting("night" if winter else "day", rng)}
    if winter:
        env.scene["lighting"].update(sky_top=[0.55, 0.6, 0.7], sky_horizon=[0.75, 0.78, 0.82], fog_color=[0.7, 0.72, 0.78],
                                     ambient=[0.3, 0.32, 0.38], fog_density=0.04)
    return env


def forest(rng: np.random.Generator) -> Environment:
    return _forest(rng, winter=False)


def forest_winter(rng: np.random.Generator) -> Environment:
    return _forest(rng, winter=True)


def canyon(rng: np.random.Generator) -> Environment:
    length = rng.uniform(60, 80)
    route = s_route(rng, length, rng.uniform(4, 7))
    env = Environment("canyon", {}, route, False, 3.0, 3.5, 1.0)
    env.objects.append(ground(material("noise", (0.7, 0.45, 0.3), (0.55, 0.35, 0.25), 1.2)))

    def rock() -> Json:
        return material("noise", jitter_color(rng, (0.65, 0.38, 0.25)), (0.45, 0.28, 0.2), rng.uniform(0.8, 2.0))

    for x in np.arange(-5, length + 5, 3.0):
        for side in (-1, 1):
            centre_y = float(np.interp(x, route[:, 0], route[:, 1]))
            y = centre_y + side * rng.uniform(6.5, 8.5)
            h = rng.uniform(6, 15)
            env.objects.append(box((float(x), y, -h / 2), (2.0, 1.8, h / 2), rock(), ROCK, yaw=float(rng.uniform(-0.4, 0.4))))
    scatter(rng, env, 12, length, lambda: rng.uniform(0.5, 1.2),
            lambda x, y, r: sphere((x + length / 2, y * 0.2, -r * 0.6), r, rock(), ROCK))
    env.scene = {"objects": env.objects, "lighting": lighting("desert", rng)}
    return env


def _room(env: Environment, rng: np.random.Generator, hx: float, hy: float, height: float, wall: Json) -> None:
    t = 0.3
    env.objects.append(box((0, hy + t, -height / 2), (hx + t, t, height / 2), wall, WALL))
    env.objects.append(box((0, -hy - t, -height / 2), (hx + t, t, height / 2), wall, WALL))
    env.objects.append(box((hx + t, 0, -height / 2), (t, hy + t, height / 2), wall, WALL))
    env.objects.append(box((-hx - t, 0, -height / 2), (t, hy + t, height / 2), wall, WALL))
    env.objects.append({"shape": {"type": "plane", "normal": [0, 0, 1], "offset": height},
                        "material": material("checker", (0.85, 0.85, 0.82), (0.75, 0.75, 0.72), 1.2), "id": CEILING})


def rooms(rng: np.random.Generator) -> Environment:
    rx, ry = rng.uniform(5, 7), rng.uniform(4, 5.5)
    route = loop_route(rng, rx, ry)
    env = Environment("rooms", {}, route, True, 1.4, 1.6, 0.5)
    env.objects.append(ground(material("checker", jitter_color(rng, (0.6, 0.45, 0.3)), (0.45, 0.32, 0.2), 0.8)))
    _room(env, rng, rx * 1.15 + 2.5, ry * 1.15 + 2.5, 3.2,
          material("stripes", jitter_color(rng, (0.8, 0.75, 0.65)), (0.7, 0.6, 0.5), 0.6))

    def furniture(x: float, y: float, r: float) -> Json:
        if rng.uniform() < 0.3:
            return sphere((x, y, -r), r, material("noise", jitter_color(rng, (0.3, 0.4, 0.7)), (0.7, 0.3, 0.3), 0.3), BALL)
        h = rng.uniform(0.4, 1.6)
        return box((x, y, -h / 2), (r * 0.7, r * 0.7, h / 2),
                   material("checker", jitter_color(rng, (0.5, 0.35, 0.25)), (0.3, 0.2, 0.15), 0.25), CRATE, yaw=float(rng.uniform(0, 3)))

    scatter(rng, env, 14, max(rx, ry) * 1.15 + 2.0, lambda: rng.uniform(0.3, 0.7), furniture, 0.3)
    env.scene = {"objects": env.objects, "lighting": lighting("indoor", rng)}
    return env


def warehouse(rng: np.random.Generator) -> Environment:
    rx, ry = rng.uniform(12, 16), rng.uniform(8, 11)
    route = loop_route(rng, rx, ry)
    env = Environment("warehouse", {}, route, True, 2.0, 2.5, 0.8)
    env.objects.append(ground(material("noise", (0.45, 0.45, 0.43), (0.55, 0.55, 0.5), 1.5)))
    _room(env, rng, rx * 1.15 + 4, ry * 1.15 + 4, 8.0, material("bricks", (0.55, 0.3, 0.25), (0.7, 0.7, 0.68), 0.8))

    def shelf(x: float, y: float, r: float) -> Json:
        h = rng.uniform(2, 5)
        return box((x, y, -h / 2), (r, 0.5, h / 2), material("stripes", (0.2, 0.35, 0.6), (0.8, 0.5, 0.1), 0.4), SHELF,
                   yaw=float(rng.choice([0.0, math.pi / 2])))

    scatter(rng, env, 16, max(rx, ry) * 1.15 + 3, lambda: rng.uniform(1.0, 2.0), shelf, 0.5)
    scatter(rng, env, 20, max(rx, ry) * 1.15 + 3, lambda: 0.35,
            lambda x, y, r: cylinder(x, y, r, 8.0, material("solid", (0.6, 0.6, 0.62)), PILLAR))
    scatter(rng, env, 25, max(rx, ry) * 1.15 + 3, lambda: rng.uniform(0.4, 0.8),
            lambda x, y, r: box((x, y, -r * 0.7), (r * 0.7, r * 0.7, r * 0.7),
                                material("bricks", (0.65, 0.5, 0.3), (0.4, 0.3, 0.2), 0.3), CRATE))
    env.scene = {"objects": env.objects, "lighting": lighting("indoor", rng)}
    return env


def garden(rng: np.random.Generator) -> Environment:
    route = loop_route(rng, rng.uniform(9, 13), rng.uniform(7, 10))
    env = Environment("garden", {}, route, True, 1.5, 1.8, 0.6)
    env.objects.append(ground(material("checker", (0.3, 0.55, 0.2), (0.25, 0.48, 0.17), 2.0)))
    scatter(rng, env, 40, 18, lambda: rng.uniform(0.4, 1.0),
            lambda x, y, r: sphere((x, y, -r * 0.8), r, material("noise", jitter_color(rng, (0.2, 0.45, 0.15)), (0.6, 0.2, 0.4), 0.25),
                                   BUSH), 0.3)
    scatter(rng, env, 12, 18, lambda: rng.uniform(1.0, 2.0),
            lambda x, y, r: box((x, y, -0.5), (r, 0.2, 0.5), material("bricks", (0.75, 0.72, 0.65), (0.5, 0.48, 0.45), 0.4), WALL,
                                yaw=float(rng.uniform(0, 3))))
    scatter(rng, env, 8, 18, lambda: 0.3,
            lambda x, y, r: cylinder(x, y, r, 3.0, material("stripes", (0.9, 0.9, 0.88), (0.7, 0.7, 0.68), 0.3), PILLAR))
    env.scene = {"objects": env.objects, "lighting": lighting("day", rng)}
    return env


ENVIRONMENTS: dict[str, Callable[[np.random.Generator], Environment]] = {
    "rooms": rooms,
    "warehouse": warehouse,
    "city": city,
    "city_night": city_night,
    "forest": forest,
    "forest_winter": forest_winter,
    "canyon": canyon,
    "garden": garden,
}


def build(name: str, seed: int) -> Environment:
    """Builds environment `name` from `seed` (the same seed gives the same scene)."""
    if name not in ENVIRONMENTS:
        raise ValueError(f"unknown environment {name!r} (known: {', '.join(ENVIRONMENTS)})")
    return ENVIRONMENTS[name](np.random.default_rng(seed))
