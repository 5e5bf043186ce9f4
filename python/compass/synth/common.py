"""Helpers shared by the writers of the built-in sets."""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

from compass.utils.files import write_json_atomic, write_text_atomic

__all__ = ["Progress", "dense_loop", "manifest_entry", "seed_of", "write_json_atomic", "write_text_atomic", "wrap"]

MARKER = "synth-complete.json"


def seed_of(*parts: object) -> int:
    """A stable 64-bit seed from parts (Python's hash() of a str changes between runs)."""
    h = 1469598103934665603
    for b in "/".join(str(p) for p in parts).encode():
        h = ((h ^ b) * 1099511628211) % (1 << 64)
    return h


def wrap(angle: np.ndarray | float) -> Any:
    """Angles to (-pi, pi]."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def dense_loop(radius: float, wobble: list[tuple[int, float, float]], samples: int = 2000) -> np.ndarray:
    """A smooth closed curve r(theta) = radius * (1 + sum a sin(k theta + phase)), (samples, 2)."""
    t = np.linspace(0, 2 * math.pi, samples, endpoint=False)
    r = radius * (1 + sum(a * np.sin(k * t + ph) for k, a, ph in wobble))
    return np.stack([r * np.cos(t), r * np.sin(t)], axis=1)


def tangents(curve: np.ndarray) -> np.ndarray:
    """Unit tangents of a closed curve."""
    d = np.roll(curve, -1, axis=0) - np.roll(curve, 1, axis=0)
    out: np.ndarray = d / np.linalg.norm(d, axis=1, keepdims=True)
    return out


class Progress:
    """tqdm on stderr when wanted, else silent."""

    def __init__(self, total: int, enabled: bool, desc: str) -> None:
        self._bar = None
        if enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit="frame", file=sys.stderr)

    def update(self, n: int) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def manifest_entry(video: str, images: list[str], poses: np.ndarray, size: tuple[int, int], dt: float) -> dict[str, Any]:
    """A trajectory of the loader's manifest (docs/loader.md, "Manifest format") for an RGB video, so
    that ``compass._loader.Dataset`` indexes the racing and drone sets too."""
    h, w = size
    times = [round(dt * t, 6) for t in range(len(images))]
    return {
        "id": video,
        "streams": {"rgb": {"kind": "image", "files": images, "timestamps": times}},
        "poses": {"timestamps": times, "values": [[float(v) for v in p] for p in poses], "frame": "ned"},
        "intrinsics": {"fx": w / 2, "fy": w / 2, "cx": w / 2, "cy": h / 2},
    }
