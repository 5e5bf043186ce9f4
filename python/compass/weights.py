"""Loading trained weights, in one place: a pretrained encoder (:func:`load_encoder`, the two
lines a user needs), a fine-tuned racing or drone model (:func:`load_finetuned`), a whole
pretraining graph as it was trained (:func:`load_graph`), weights into a model built here
(:func:`load_into`), and which file a run folder means (:func:`resolve_checkpoint`: the
checkpoint chosen on validation, by ``best.json``, else the newest). ``compass`` re-exports them.

An encoder takes (B, C, T, H, W) float input prepared as training prepared it; a loaded encoder
carries that contract (``encoder.contract``) and :func:`compass.encode` applies it
(:mod:`compass.inference`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import nn

from compass import checkpoint as ckpt
from compass.checkpoint import resolve_checkpoint
from compass.inference import VO_FLOW_SCALE, InputContract
from compass.methods import config_from_sidecar
from compass.models.encoders import create_encoder
from compass.models.graph import MultimodalGraph
from compass.models.heads import RegressionModel
from compass.tasks import RegressionTask, get_task

__all__ = ["load_encoder", "load_finetuned", "load_graph", "load_into", "resolve_checkpoint"]


def _meta(path: Path) -> dict[str, Any]:
    return ckpt.read_sidecar(path) or {}


def load_encoder(path: str | Path | None, modality: str = "rgb", width: float = 0.25) -> tuple[nn.Module, float]:
    """An encoder with the weights of `path` (a pretraining checkpoint, a fine-tuned one, both
    with a sidecar that gives the width, a run folder: its best or newest checkpoint, or a
    reference ``.pth.tar``), in evaluation mode, or a random one; returns it and its width. The
    encoder carries its input's contract as ``encoder.contract`` (:class:`compass.inference.InputContract`:
    the normalisation and scales its training used, its size, ``num_features``), which
    :func:`compass.encode` applies to one's own frames."""
    if path is None:
        return _with_contract(create_encoder("resnet18_2d3d", modality, width=width), modality, None), width
    p = resolve_checkpoint(path)
    meta: dict[str, Any] = {}
    prefix = f"encoders.{modality}."
    if p.suffix == ".safetensors":
        meta = _meta(p)
        width = float(meta.get("width", meta.get("config", {}).get("width", width)))
        if "task" in meta:  # a fine-tuned model: one encoder (and a head)
            prefix = "encoder."
            held = meta.get("modality", modality)
            if held != modality:
                raise ValueError(f"{p}: a fine-tuned {meta['task']} model holds a {held} encoder, not {modality}")
        state = ckpt.load_weights(p)
    else:
        state = ckpt.import_reference(p)
        width = 1.0
    sub = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    if not sub:
        raise ValueError(f"{p}: no {modality} encoder in the checkpoint")
    encoder = create_encoder("resnet18_2d3d", modality, width=width)
    encoder.load_state_dict(sub)
    # Ready for inference (a training loop sets its own mode), with what its input must be.
    return _with_contract(encoder.eval(), modality, _loader_settings(meta)), width


def _loader_settings(meta: dict[str, Any]) -> dict[str, Any] | None:
    """The loader settings a checkpoint's encoder was trained with, from its sidecar: a pretraining
    run's ``data.loader``; a fine-tuned model's input size (and VO's flow scale)."""
    config = meta.get("config")
    if not isinstance(config, dict):
        return None
    if "task" in meta:
        settings: dict[str, Any] = {"size": config.get("size")}
        if meta["task"] == "vo":
            settings["flow_scale"] = VO_FLOW_SCALE
        return settings
    data = config.get("data")
    loader = data.get("loader") if isinstance(data, dict) else None
    return loader if isinstance(loader, dict) else None


def _with_contract(encoder: nn.Module, modality: str, loader: dict[str, Any] | None) -> nn.Module:
    setattr(encoder, "contract", InputContract.from_loader(modality, int(getattr(encoder, "feature_dim")), loader))
    return encoder


def load_finetuned(path: str | Path) -> tuple[RegressionModel, RegressionTask, dict[str, Any], Path]:
    """A fine-tuned model (encoder and head) from its checkpoint or run folder; returns it (in
    eval mode), its task, its run's configuration and the file read.

    Raises:
        ValueError: Not a fine-tuned racing or drone model.
    """
    p = resolve_checkpoint(path)
    meta = _meta(p) if p.suffix == ".safetensors" else {}
    if meta.get("task") not in ("racing", "drone"):
        raise ValueError(f"{p}: not a fine-tuned racing or drone model (its sidecar names no such task)")
    task = get_task(str(meta["task"]))
    encoder = _with_contract(create_encoder("resnet18_2d3d", "rgb", width=float(meta.get("width", 1.0))), "rgb",
                             _loader_settings(meta))
    model = RegressionModel(encoder, task.outputs)
    model.load_state_dict(ckpt.load_weights(p))
    return model.eval(), task, dict(meta.get("config", {})), p


def load_graph(path: str | Path) -> MultimodalGraph:
    """A :class:`MultimodalGraph` rebuilt from a checkpoint (``.safetensors`` with its ``.json``
    sidecar) as it was trained, with its weights.

    Raises:
        FileNotFoundError: No sidecar beside the weights.
        ValueError: A sidecar that names no graph.
    """
    weights = Path(path)
    sidecar = weights.with_suffix(".json")
    recorded = ckpt.read_sidecar(weights)
    if recorded is None:
        raise FileNotFoundError(f"{sidecar}: no sidecar beside {weights.name}, so the graph it was trained with is unknown")
    try:
        config = config_from_sidecar(recorded)
    except (ValueError, KeyError) as e:
        raise ValueError(f"{sidecar}: {e}") from e
    model = MultimodalGraph(config)
    model.load_state_dict(ckpt.load_weights(weights))
    return model


def load_into(model: nn.Module, source: str | Path, what: str = "weights") -> Path:
    """Loads the weights of `source` (a checkpoint file, or a run folder: its chosen or newest
    checkpoint) into `model`; returns the file read.

    Raises:
        ValueError: They do not fit `model`; the message names the file and `what` they were for.
    """
    path = resolve_checkpoint(source)
    try:
        model.load_state_dict(ckpt.load_weights(path))
    except RuntimeError as e:
        missing = str(e).splitlines()[0]
        raise ValueError(f"{path}: {what} do not fit this run's graph ({missing}); pass the preset and graph settings "
                         "it was trained with") from None
    return path
