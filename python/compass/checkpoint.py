"""Checkpoints: weights as safetensors with a JSON sidecar, the training state for exact
resume, atomic writes, and an importer of the reference COMPASS ``.pth.tar`` layout.

Files of step S under ``OUT/checkpoints/``: ``step_S.safetensors`` (every weight and buffer),
``step_S.json`` (config, modalities, key schema) and ``step_S.state.pt`` (optimiser, step,
RNG state, loader cursor; tensors and plain values only, so ``weights_only=True`` loads it).
Each is written to a temporary file and renamed: a crash never leaves half a checkpoint.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

__all__ = ["import_reference", "latest_step", "load_state", "load_weights", "restore", "save_checkpoint"]

# Reference key prefixes (SPEC.md 3.4) -> ours.
REFERENCE_PREFIXES = {
    "backbone_rgb.": "encoders.rgb.",
    "backbone_flow.": "encoders.flow.",
    "backbone_depth.": "encoders.depth.",
    "backbone_seg.": "encoders.seg.",
    "module.backbone.": "encoders.rgb.",
    "agg_f_flow.": "aggregate.agg_f.",
    "agg_b_flow.": "aggregate.agg_b.",
}


def _atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save_checkpoint(folder: Path, step: int, model: torch.nn.Module, sidecar: dict[str, Any], state: dict[str, Any]) -> Path:
    """Writes the three files of `step`; returns the weights' path."""
    folder.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    # The reference registers each ConvGRU cell twice; safetensors refuses shared storage.
    weights = {k: v.clone() for k, v in weights.items()}
    base = folder / f"step_{step:07d}"
    _atomic(base.with_suffix(".safetensors"), lambda p: save_file(weights, str(p)))
    meta = {**sidecar, "step": step, "keys": {k: list(v.shape) for k, v in weights.items()}}
    _atomic(base.with_suffix(".json"), lambda p: p.write_text(json.dumps(meta, indent=1)))
    _atomic(folder / f"step_{step:07d}.state.pt", lambda p: torch.save(state, p))
    return base.with_suffix(".safetensors")


def latest_step(folder: Path) -> int | None:
    """The newest step with all three files, or None."""
    steps = []
    for p in folder.glob("step_*.state.pt"):
        m = re.fullmatch(r"step_(\d+)\.state\.pt", p.name)
        if m and (folder / f"step_{m.group(1)}.safetensors").is_file():
            steps.append(int(m.group(1)))
    return max(steps) if steps else None


def load_weights(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))


def load_state(folder: Path, step: int) -> dict[str, Any]:
    state: dict[str, Any] = torch.load(folder / f"step_{step:07d}.state.pt", map_location="cpu", weights_only=True)
    return state


def restore(folder: Path, step: int, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
            loader: Any = None) -> dict[str, Any]:
    """Puts a run back where checkpoint `step` left it: weights, optimiser, torch's RNG and, if
    given, the loader's position. Returns the training state."""
    model.load_state_dict(load_weights(folder / f"step_{step:07d}.safetensors"))
    state = load_state(folder, step)
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["torch_rng"])
    if loader is not None:
        loader.load_state_dict(state["loader"])
    return state


def import_reference(path: Path) -> dict[str, torch.Tensor]:
    """Reads a reference COMPASS checkpoint (``{"state_dict": ...}`` with ``backbone_rgb.``,
    ``backbone_flow.``, ``agg_f_flow.``, ``agg_b_flow.`` or ``module.backbone.`` keys) without
    unpickling code, and renames its keys to this package's (unknown prefixes are dropped).

    The flow GRU (``agg_f_flow``, ``agg_b_flow``) becomes the shared aggregator G
    (``aggregate.agg_f``, ``aggregate.agg_b``). The reference feeds it ``relu(backbone_flow(x))``;
    so does the default graph (``aggregate="before_projection"``), so the weights are used on the
    inputs they were trained on. Under ``aggregate="after_projection"`` they would sit behind F_m.

    Raises:
        ValueError: No known key in the file.
    """
    raw = torch.load(path, map_location="cpu", weights_only=True)
    state = raw.get("state_dict", raw) if isinstance(raw, dict) else raw
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        for old, new in REFERENCE_PREFIXES.items():
            if key.startswith(old):
                out[new + key[len(old):]] = value
                break
    if not out:
        raise ValueError(f"{path}: no key with a reference prefix ({', '.join(REFERENCE_PREFIXES)})")
    return out
