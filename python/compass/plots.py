"""PNG figures: metric curves and trajectories (matplotlib, no display needed). Each figure is
written to a temporary file and renamed."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from compass.utils.files import atomic_write

__all__ = ["plot_axes", "plot_curves", "plot_trajectory"]


def _figure() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, png: Path) -> None:
    atomic_write(png, lambda p: fig.savefig(p, dpi=100, format="png"))


def plot_curves(rows: Sequence[dict[str, Any]], x: str, keys: Sequence[str], png: Path, ylabel: str = "",
                extra: Sequence[tuple[Sequence[str], str]] = ()) -> None:
    """One line per key of `rows` against `x` (e.g. losses against the step); each of `extra`
    (keys, label) is a panel below, drawn through the rows where its keys have values (e.g.
    probe errors measured every N steps)."""
    if not rows:
        return
    plt = _figure()
    panels = [(keys, ylabel), *[(k, label) for k, label in extra if any(r.get(key) not in (None, "") for r in rows for key in k)]]
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 4 * len(panels)), squeeze=False)
    for ax, (names, label) in zip(axes[:, 0], panels):
        for key in names:
            pts = [(float(r[x]), float(r[key])) for r in rows if r.get(key) not in (None, "")]
            if pts:
                ax.plot(*zip(*pts), marker="o" if len(pts) < 30 else None, label=key)
        ax.set_xlabel(x)
        ax.set_ylabel(label)
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, png)
    plt.close(fig)


def plot_axes(png: Path, labels: Sequence[tuple[str, str]], draw: Callable[[Sequence[Any]], None]) -> None:
    """A row of panels, one per (x label, y label), drawn by `draw(axes)`, with grids and
    legends."""
    plt = _figure()
    fig, axes = plt.subplots(1, len(labels), figsize=(5.5 * len(labels), 4), squeeze=False)
    draw(list(axes[0]))
    for ax, (xlabel, ylabel) in zip(axes[0], labels):
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    _save(fig, png)
    plt.close(fig)


def plot_trajectory(gt: np.ndarray, est: np.ndarray, png: Path, title: str = "", label: str = "estimate") -> None:
    """Ground truth against an estimate, seen from above (x and z of KITTI's camera frame)."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(gt[:, 0, 3], gt[:, 2, 3], label="ground truth")
    ax.plot(est[:, 0, 3], est[:, 2, 3], label=label)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(title)
    ax.axis("equal")
    ax.legend()
    _save(fig, png)
    plt.close(fig)
