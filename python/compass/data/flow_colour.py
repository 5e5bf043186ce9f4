"""Optical flow as a picture: the colour wheel of the Middlebury flow benchmark (and of TartanAir's
own tools), the hue the direction and the saturation the length, white where nothing moves; and a
preview of a dataset's flow as the loader gives it (files, or derived from depth and poses) beside
its RGB frames (``python -m compass.data.flow ROOT --preview flow.png``)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from compass import _loader
from compass.data.settings import LoaderConfig
from compass.utils.files import atomic_write

__all__ = ["colour_wheel", "flow_to_colour", "preview"]

# Hue segments of the wheel, in colours each: red-yellow, yellow-green, green-cyan, cyan-blue,
# blue-magenta, magenta-red (Baker et al., "A Database and Evaluation Methodology for Optical Flow").
_SEGMENTS = (15, 6, 4, 11, 13, 6)


def colour_wheel() -> np.ndarray:
    """The wheel's colours, (55, 3) float in [0, 1], from red through yellow, green, cyan, blue
    and magenta back towards red."""
    ry, yg, gc, cb, bm, mr = _SEGMENTS
    ramps = []
    for n, (start, end) in zip((ry, yg, gc, cb, bm, mr),
                               (((1, 0, 0), (1, 1, 0)), ((1, 1, 0), (0, 1, 0)), ((0, 1, 0), (0, 1, 1)),
                                ((0, 1, 1), (0, 0, 1)), ((0, 0, 1), (1, 0, 1)), ((1, 0, 1), (1, 0, 0)))):
        t = np.arange(n)[:, None] / n
        ramps.append((1 - t) * np.asarray(start, float) + t * np.asarray(end, float))
    return np.concatenate(ramps)


def flow_to_colour(flow: np.ndarray, max_norm: float | None = None) -> np.ndarray:
    """(H, W, 2) flow (u right, v down) as uint8 RGB (H, W, 3): the direction as hue, the length
    relative to `max_norm` (default: the longest finite vector) as saturation; lengths beyond it
    are darkened, non-finite vectors black."""
    u, v = flow[..., 0].astype(np.float64), flow[..., 1].astype(np.float64)
    bad = ~(np.isfinite(u) & np.isfinite(v))
    u, v = np.where(bad, 0.0, u), np.where(bad, 0.0, v)
    radius = np.hypot(u, v)
    scale = max_norm if max_norm is not None else float(radius.max())
    radius = radius / max(scale, 1e-9)
    wheel = colour_wheel()
    n = len(wheel)
    position = (np.arctan2(-v, -u) / np.pi + 1) / 2 * (n - 1)  # 0 .. n-1 around the wheel
    k0 = np.floor(position).astype(int) % n
    k1 = (k0 + 1) % n
    f = (position - np.floor(position))[..., None]
    colour = (1 - f) * wheel[k0] + f * wheel[k1]
    r = radius[..., None]
    colour = np.where(r <= 1, 1 - r * (1 - colour), colour * 0.75)
    colour[bad] = 0.0
    return np.asarray(np.round(colour * 255), np.uint8)


def preview(root: str | Path, out: Path, trajectory: str, pairs: int = 4, size: tuple[int, int] = (120, 160)) -> Path:
    """A PNG at `out` of the first `pairs` frames of `trajectory` (an id of a trajectory with RGB
    and flow, files or derived): each row an RGB frame and its flow to the next frame in the
    wheel's colours, all rows on one scale; returns `out`."""
    one = _loader.Dataset(str(root), trajectories=[trajectory])
    config = LoaderConfig(modalities=("rgb", "flow"), batch_size=pairs, num_blocks=1, block_len=1, start_step=1, size=size,
                          shuffle=False, drop_last=False, allow_overlap=True, num_threads=1)
    batch = next(iter(_loader.ClipLoader(one, config.settings())))
    rgb = np.moveaxis(np.asarray(batch["rgb"])[:, 0, :, 0], 1, -1)  # (P, H, W, 3)
    flow = np.moveaxis(np.asarray(batch["flow"])[:, 0, :, 0], 1, -1)  # (P, H, W, 2), output pixels
    longest = float(np.nanmax(np.hypot(flow[..., 0], flow[..., 1]))) if flow.size else 1.0
    rows = [np.concatenate([r, flow_to_colour(f, longest)], axis=1) for r, f in zip(rgb, flow)]
    picture = np.concatenate(rows, axis=0)

    def write(tmp: Path) -> None:
        ok, encoded = cv2.imencode(".png", cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
        if not ok:
            raise OSError(f"{out}: PNG encoding failed")
        tmp.write_bytes(encoded.tobytes())

    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, write)
    return out
