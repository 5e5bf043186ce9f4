"""Checkpoints: weights as safetensors with a JSON sidecar, the training state for exact
resume, atomic writes, and an importer of the reference COMPASS ``.pth.tar`` layout.

A checkpoint is named by what its run counts: ``step_S`` for pretraining and visual odometry
(optimiser steps), ``epoch_E`` for fine-tuning (epochs); every function here takes that `unit`
(default ``step``). Files of step S under ``OUT/checkpoints/``: ``step_S.safetensors`` (every
weight and buffer), ``step_S.json`` (config, modalities, key schema) and ``step_S.state.pt``
(optimiser, step, RNG state, loader cursor; tensors and plain values only, so
``weights_only=True`` loads it).
Each is written to a temporary file and renamed: a crash never leaves half a checkpoint.

A checkpoint proves itself: the sidecar holds the SHA-256 of the weights and of the training
state, and :func:`restore` refuses one whose files do not match it, whose weights or optimiser
state hold NaN or inf, or that does not fit the model, the optimiser or the loader
(:class:`CheckpointError`, naming the file and the reason); ``--resume auto`` then says so and
falls back to the previous checkpoint.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import re
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from compass.utils.files import atomic_write, write_csv_atomic

__all__ = ["CheckpointError", "non_finite", "resolve_checkpoint", "verify_files", "checkpoint_steps", "cut_csv", "import_reference",
           "latest_step", "load_state",
           "load_weights", "prune_checkpoints", "read_sidecar", "restore", "resume_latest", "save_checkpoint", "weights_path"]


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read (truncated, empty, not what its name says); the
    message names the file."""

# Reference key prefixes (docs/reference.md, section 5) -> ours.
REFERENCE_PREFIXES = {
    "backbone_rgb.": "encoders.rgb.",
    "backbone_flow.": "encoders.flow.",
    "backbone_depth.": "encoders.depth.",
    "backbone_seg.": "encoders.seg.",
    "module.backbone.": "encoders.rgb.",
    "agg_f_flow.": "aggregate.agg_f.",
    "agg_b_flow.": "aggregate.agg_b.",
}


UNITS = ("step", "epoch")


def _files(folder: Path, step: int, unit: str = "step") -> tuple[Path, Path, Path]:
    if unit not in UNITS:
        raise ValueError(f"a checkpoint counts steps or epochs, not {unit!r}")
    name = f"{unit}_{step:07d}"
    return folder / f"{name}.safetensors", folder / f"{name}.json", folder / f"{name}.state.pt"


def save_checkpoint(folder: Path, step: int, model: torch.nn.Module, sidecar: dict[str, Any], state: dict[str, Any],
                    unit: str = "step") -> Path:
    """Writes the three files of `step` (the training state last, so that a step counts only
    once all are there); returns the weights' path. On a write error none of them is left."""
    folder.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    # The reference registers each ConvGRU cell twice; safetensors refuses shared storage.
    weights = {k: v.clone() for k, v in weights.items()}
    weights_path, sidecar_path, state_path = _files(folder, step, unit)
    state_bytes = io.BytesIO()
    try:
        torch.save(state, state_bytes)
    except OSError as e:
        raise OSError(e.errno, f"{state_path}: {e.strerror or e}") from e
    digests: dict[str, str] = {}

    def write_weights(tmp: Path) -> None:
        save_file(weights, str(tmp))
        digests["weights_sha256"] = _sha256(tmp.read_bytes())

    try:
        atomic_write(weights_path, write_weights)
        meta = {**sidecar, unit: step, "keys": {k: list(v.shape) for k, v in weights.items()}, **digests,
                "state_sha256": _sha256(state_bytes.getvalue())}
        atomic_write(sidecar_path, lambda p: p.write_text(json.dumps(meta, indent=1)))
        atomic_write(state_path, lambda p: p.write_bytes(state_bytes.getvalue()))
    except BaseException as e:
        for p in (weights_path, sidecar_path, state_path):
            p.unlink(missing_ok=True)
        if isinstance(e, Exception) and not isinstance(e, OSError):  # safetensors' own error on a full disk
            raise OSError(f"{weights_path}: cannot write the checkpoint: {e}") from e
        raise
    return weights_path


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def verify_files(folder: Path, step: int, unit: str = "step") -> None:
    """Checks checkpoint `step`'s files against the digests its sidecar records (a checkpoint
    of an older release, which recorded none, passes).

    Raises:
        CheckpointError: A file differs from what was written (a bit flip, a partial copy).
    """
    weights, _, state = _files(folder, step, unit)
    meta = read_sidecar(weights) or {}
    for path, key in ((weights, "weights_sha256"), (state, "state_sha256")):
        want = meta.get(key)
        if want is not None and _sha256(path.read_bytes()) != want:
            raise CheckpointError(f"{path}: its SHA-256 is not the one its sidecar records: the file changed after "
                                  "it was written")


def non_finite(tensors: Any, where: str = "") -> str | None:
    """The name of the first tensor (or number) in a nested state holding NaN or inf, or None."""
    if isinstance(tensors, torch.Tensor):
        if tensors.is_floating_point() and not bool(torch.isfinite(tensors).all()):
            return where or "a tensor"
        return None
    if isinstance(tensors, float):
        return None if math.isfinite(tensors) else (where or "a number")
    if isinstance(tensors, dict):
        items: Any = tensors.items()
    elif isinstance(tensors, (list, tuple)):
        items = enumerate(tensors)
    else:
        return None
    for k, v in items:
        bad = non_finite(v, f"{where}.{k}" if where else str(k))
        if bad is not None:
            return bad
    return None


def weights_path(folder: Path, step: int, unit: str = "step") -> Path:
    """The ``.safetensors`` file of checkpoint `step` in `folder`."""
    return _files(folder, step, unit)[0]


def read_sidecar(weights: Path) -> dict[str, Any] | None:
    """The JSON sidecar beside a ``.safetensors`` file, or None when there is none.

    Raises:
        CheckpointError: The sidecar cannot be read or is not a JSON object.
    """
    sidecar = Path(weights).with_suffix(".json")
    if not sidecar.is_file():
        return None
    try:
        meta = json.loads(sidecar.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{sidecar}: cannot read the sidecar: {e}") from e
    if not isinstance(meta, dict):
        raise CheckpointError(f"{sidecar}: the sidecar is a {type(meta).__name__}, not an object")
    return meta


def checkpoint_steps(folder: Path, unit: str = "step") -> list[int]:
    """Steps (or epochs) with all three files, newest first."""
    steps = []
    for p in folder.glob(f"{unit}_*.state.pt"):
        m = re.fullmatch(rf"{unit}_(\d+)\.state\.pt", p.name)
        if m and all(f.is_file() for f in _files(folder, int(m.group(1)), unit)):
            steps.append(int(m.group(1)))
    return sorted(steps, reverse=True)


def prune_checkpoints(folder: Path, keep_last: int, keep: tuple[int, ...] = (), drop_all: bool = False,
                      unit: str = "step") -> list[int]:
    """Deletes every checkpoint of `folder` but the newest `keep_last` and the steps in `keep`
    (e.g. the best epoch); `keep_last` 0 keeps all, unless `drop_all`. Returns the steps
    deleted. The training state goes first, so that a deletion cut short leaves no step that
    looks complete."""
    if keep_last <= 0 and not drop_all:
        return []
    doomed = [s for s in checkpoint_steps(folder, unit)[max(keep_last, 0):] if s not in keep]
    for step in doomed:
        weights, sidecar, state = _files(folder, step, unit)
        for p in (state, weights, sidecar):
            p.unlink(missing_ok=True)
    return doomed


def latest_step(folder: Path, unit: str = "step") -> int | None:
    """The newest step (or epoch) with all three files, or None."""
    steps = checkpoint_steps(folder, unit)
    return steps[0] if steps else None


def load_weights(path: Path) -> dict[str, torch.Tensor]:
    """The tensors of a ``.safetensors`` file.

    Raises:
        CheckpointError: The file is empty, truncated or not safetensors.
    """
    try:
        return load_file(str(path))
    except Exception as e:  # safetensors raises its own SafetensorError, and OSError
        raise CheckpointError(f"{path}: cannot read the weights: {e}") from e


def load_state(folder: Path, step: int, unit: str = "step") -> dict[str, Any]:
    """The training state of `step`, loaded with ``weights_only=True`` (no code runs).

    Raises:
        CheckpointError: The file is empty, truncated, or holds anything but tensors and plain
            values.
    """
    path = _files(folder, step, unit)[2]
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # EOFError, RuntimeError, pickle.UnpicklingError
        raise CheckpointError(f"{path}: cannot read the training state: {e}") from e
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: the training state is a {type(state).__name__}, not a dict")
    return state


def restore(folder: Path, step: int, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
            loader: Any = None, check: Any = None, unit: str = "step") -> dict[str, Any]:
    """Puts a run back where checkpoint `step` left it: weights, optimiser, torch's RNG and, if
    given, the loader's position. Returns the training state. Both files are read before
    anything is changed, so a file that cannot be read leaves the model as it was; `check`, if
    given, is called with the step and the training state in between (to refuse a checkpoint
    this run cannot continue; what it raises is not caught).

    Raises:
        CheckpointError: A file of the checkpoint cannot be read.
    """
    weights_file, _, state_file = _files(folder, step, unit)
    weights = load_weights(weights_file)
    state = load_state(folder, step, unit)
    if check is not None:
        check(step, state)
    verify_files(folder, step, unit)
    for name, tensors, path in (("weight", weights, weights_file), ("optimiser state", state.get("optimizer"), state_file)):
        bad = non_finite(tensors)
        if bad is not None:
            raise CheckpointError(f"{path}: {name} {bad} holds NaN or inf")
    # What the run had, put back if any part of the checkpoint does not fit: a refused checkpoint
    # leaves the model, the optimiser and the RNG as they were.
    before = ({k: v.clone() for k, v in model.state_dict().items()}, optimizer.state_dict(), torch.get_rng_state())
    try:
        model.load_state_dict(weights)
    except RuntimeError as e:
        model.load_state_dict(before[0])
        raise CheckpointError(f"{weights_file}: does not fit the model ({str(e).splitlines()[0]} ...)") from None
    try:
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        if loader is not None:
            loader.load_state_dict(state["loader"])
    except (KeyError, ValueError, TypeError, RuntimeError) as e:
        model.load_state_dict(before[0])
        optimizer.load_state_dict(before[1])
        torch.set_rng_state(before[2])
        raise CheckpointError(f"{state_file}: its training state does not fit this run ({type(e).__name__}: {e})") from None
    return state


def resume_latest(folder: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer, loader: Any = None,
                  log: Any = print, check: Any = None, unit: str = "step") -> dict[str, Any] | None:
    """Restores the newest checkpoint in `folder` that can be read, saying which newer ones were
    skipped and why; returns its training state, or None when there is none.

    Args:
        check: As for :func:`restore`.
    """
    for step in checkpoint_steps(folder, unit):
        try:
            return restore(folder, step, model, optimizer, loader, check, unit)
        except CheckpointError as e:
            log(f"skipping checkpoint {unit} {step}: {e}")
    return None


def cut_csv(path: Path, column: str, last: int) -> None:
    """Drops the rows of a metrics CSV whose `column` is beyond `last` (steps logged after the
    checkpoint a run resumes from, which it will log again), atomically."""
    if not path.is_file():
        return
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = reader.fieldnames or []
        # A row cut short by a crash (a missing value) goes too, and so does the header written again.
        rows = [r for r in reader if None not in r.values() and (r.get(column) or "").strip()
                and r[column] != column and float(r[column]) <= last]
    write_csv_atomic(path, rows, fields)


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
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # EOFError, RuntimeError, pickle.UnpicklingError (code it refused to run)
        raise CheckpointError(f"{path}: cannot read the reference checkpoint: {e}") from e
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


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file; a run folder gives its best epoch's (by ``best.json``), else its latest.

    Raises:
        FileNotFoundError: Nothing there, or a folder without checkpoints.
    """
    p = Path(path)
    if p.is_file():
        return p
    if not p.is_dir():
        # A fine-tuning run of one repeat is OUT itself; OUT/run0, run1, ... exist only with --repeats > 1.
        hint = (f"; {p.parent} is a run folder: pass it" if (p.parent / "config.json").is_file()
                or (p.parent / "checkpoints").is_dir() else "")
        raise FileNotFoundError(f"{p}: no such checkpoint file or run folder{hint}")
    best = p / "best.json"
    if best.is_file():
        weights = p / str(json.loads(best.read_text()).get("weights", ""))
        if weights.is_file():
            return weights
    folder = p / "checkpoints" if (p / "checkpoints").is_dir() else p
    for unit in UNITS:
        count = latest_step(folder, unit)
        if count is not None:
            return weights_path(folder, count, unit)
    raise FileNotFoundError(f"{p}: no checkpoint in this folder (expected checkpoints/step_N.safetensors or "
                            "epoch_N.safetensors)")
