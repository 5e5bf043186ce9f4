"""Fixtures shared by the test suite: small datasets written to temporary folders."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest


def write_tartanair_trajectory(
    folder: Path, frames: int, height: int = 24, width: int = 32, seed: int = 0
) -> None:
    """A TartanAir trajectory: image_left PNGs, depth/seg .npy, flow + mask .npy, poses."""
    rng = np.random.default_rng(seed)
    for sub in ("image_left", "depth_left", "seg_left", "flow"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:height, 0:width]
    lines = []
    for i in range(frames):
        base = (xx * 7 + yy * 3 + i * 11 + seed * 17) % 256
        rgb = np.stack([base, (base * 2) % 256, 255 - base], axis=-1).astype(np.uint8)
        rgb = np.clip(rgb.astype(int) + rng.integers(-20, 20, rgb.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"image_left/{i:06d}_left.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        depth = (1.0 + xx + yy + i).astype(np.float32)
        np.save(folder / f"depth_left/{i:06d}_left_depth.npy", depth)
        np.save(folder / f"seg_left/{i:06d}_left_seg.npy", ((xx // 4 + i) % 7).astype(np.uint8))
        if i + 1 < frames:
            flow = np.stack([np.full_like(depth, 2.0 + i), np.full_like(depth, -1.0)], axis=-1)
            np.save(folder / f"flow/{i:06d}_{i + 1:06d}_flow.npy", flow.astype(np.float32))
            np.save(folder / f"flow/{i:06d}_{i + 1:06d}_mask.npy", np.zeros((height, width), np.uint8))
        lines.append(f"{0.5 * i} {0.1 * i} 0 0 0 0 1")
    (folder / "pose_left.txt").write_text("\n".join(lines) + "\n")


def write_tartanair(root: Path, frames: int = 13, height: int = 24, width: int = 32) -> Path:
    """Two environments x two difficulties, one trajectory each."""
    seed = 0
    for env in ("office", "ocean"):
        for i, difficulty in enumerate(("Easy", "Hard")):
            write_tartanair_trajectory(root / env / difficulty / f"P00{i}", frames, height, width, seed)
            seed += 1
    return root


@pytest.fixture(scope="session")
def tartanair(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A read-only TartanAir-format dataset shared by the session (do not modify it)."""
    return write_tartanair(tmp_path_factory.mktemp("tartanair"))


@pytest.fixture()
def tartanair_copy(tmp_path: Path) -> Path:
    """A TartanAir-format dataset that a test may break."""
    return write_tartanair(tmp_path / "tartanair", frames=9)


def write_manifest(root: Path, trajectories: list[dict[str, object]]) -> Path:
    path = root / "manifest.json"
    path.write_text(json.dumps({"version": 1, "trajectories": trajectories}))
    return path
