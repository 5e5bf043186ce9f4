"""The regression tasks' model and training loop: an encoder from a checkpoint (ours or the
reference layout) or from scratch, a two-layer MLP head on the pooled features, L1 (default) or
MSE, per-epoch validation, CSV metrics, atomic checkpoints, resume, and train/validation curves.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from compass import checkpoint as ckpt
from compass.data.annotations import clips, read_video_annotations
from compass.finetune.data import ClipDataset
from compass.models.encoders import create_encoder
from compass.plots import plot_curves
from compass.utils.files import write_csv_atomic

__all__ = ["RegressionConfig", "RegressionModel", "load_encoder", "run"]


@dataclass(frozen=True)
class RegressionConfig:
    """One fine-tuning run (saved as config.json)."""

    task: str
    data: str
    train_ann: str
    val_ann: str
    target: str  # annotation key: "steering" or "vel"
    outputs: int
    checkpoint: str | None = None  # ours (.safetensors) or the reference .pth.tar; None: scratch
    freeze: bool = False
    width: float = 0.25
    size: tuple[int, int] = (64, 64)
    clip_len: int = 2
    batch_size: int = 16
    epochs: int = 5
    lr: float = 1e-4
    loss: str = "l1"
    data_fraction: float = 1.0
    max_train_clips: int | None = None
    seed: int = 0


class RegressionModel(nn.Module):
    """Encoder -> mean over (T, H, W) -> Linear(D, 128) -> ReLU -> Linear(128, outputs)
    (the reference's MLP head; orthogonal init, gain 0.1)."""

    def __init__(self, encoder: nn.Module, outputs: int) -> None:
        super().__init__()
        self.encoder = encoder
        dim = int(getattr(encoder, "feature_dim"))
        self.head = nn.Sequential(nn.Linear(dim, 128), nn.ReLU(inplace=True), nn.Linear(128, outputs))
        for m in self.head:
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight, gain=0.1)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features = self.encoder(x).mean(dim=(2, 3, 4))  # (B, D)
        out: torch.Tensor = self.head(features)
        return out


def load_encoder(path: str | None, modality: str, width: float) -> tuple[nn.Module, float]:
    """An encoder with the weights of `path` (a pretraining checkpoint, a fine-tuned one, both
    with a sidecar that gives the width, or a reference ``.pth.tar``), or a random one; returns it
    and its width."""
    if path is None:
        return create_encoder("resnet18_2d3d", modality, width=width), width
    p = Path(path)
    prefix = f"encoders.{modality}."
    if p.suffix == ".safetensors":
        sidecar = p.with_suffix(".json")
        if sidecar.is_file():
            meta = json.loads(sidecar.read_text())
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
    return encoder, width


def run(
    cfg: RegressionConfig,
    out: Path,
    metrics: Callable[[np.ndarray, np.ndarray], dict[str, float]],
    normalize: Callable[[np.ndarray], np.ndarray] | None = None,
    resume: bool = True,
    log: Callable[[str], None] = print,
    progress: bool = False,
) -> dict[str, float]:
    """Trains and validates; returns the last epoch's validation metrics, the best epoch's by the
    last metric (``best_<metric>``, ``best_epoch``), and those of the constant predictor
    (``const_<metric>``: the training targets' median under L1, their mean under MSE, the best
    constant for each loss), which needs no learning and says what the numbers mean."""
    torch.manual_seed(cfg.seed)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    root = Path(cfg.data)
    train_clips = clips(read_video_annotations(root / cfg.train_ann, cfg.target), cfg.clip_len)
    val_clips = clips(read_video_annotations(root / cfg.val_ann, cfg.target), cfg.clip_len)
    if cfg.data_fraction < 1.0:
        keep = np.random.default_rng(cfg.seed).permutation(len(train_clips))[: max(1, round(cfg.data_fraction * len(train_clips)))]
        train_clips = [train_clips[i] for i in sorted(keep)]
    if cfg.max_train_clips is not None:
        train_clips = train_clips[: cfg.max_train_clips]
    if not train_clips or not val_clips:
        raise ValueError(f"{root}: no clips of {cfg.clip_len} valid frames in {cfg.train_ann} or {cfg.val_ann}")
    baseline = constant_baseline(train_clips, val_clips, metrics, normalize, cfg.loss)
    log("constant predictor (no learning): " + ", ".join(f"{k[6:]} {v:.4f}" for k, v in baseline.items()))
    encoder, width = load_encoder(cfg.checkpoint, "rgb", cfg.width)
    model = RegressionModel(encoder, cfg.outputs)
    if cfg.freeze:
        for p in model.encoder.parameters():
            p.requires_grad_(False)
    mode = "frozen encoder, head trained" if cfg.freeze else "full fine-tuning"
    source = cfg.checkpoint or "scratch (random initialisation)"
    log(f"compass.finetune {cfg.task}: {mode}; encoder from {source} (width {width}); "
        f"{len(train_clips)} training clips, {len(val_clips)} validation clips")
    train = torch.utils.data.DataLoader(ClipDataset(root, train_clips, cfg.size, normalize), batch_size=cfg.batch_size,
                                        shuffle=True, generator=torch.Generator().manual_seed(cfg.seed))
    val = torch.utils.data.DataLoader(ClipDataset(root, val_clips, cfg.size, normalize), batch_size=cfg.batch_size)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    loss_fn = nn.L1Loss() if cfg.loss == "l1" else nn.MSELoss()
    folder = out / "checkpoints"
    state = ckpt.resume_latest(folder, model, optimizer, log=log) if resume else None
    start = int(state["step"]) if state is not None else None
    rows: list[dict[str, Any]] = []
    if start is not None:
        rows = list(csv.DictReader((out / "metrics.csv").open())) if (out / "metrics.csv").is_file() else []
        rows = [{k: float(v) for k, v in r.items()} for r in rows]
        rows = [r for r in rows if r["epoch"] <= start]  # epochs after that checkpoint run again
        log(f"resumed after epoch {start}")
    result: dict[str, float] = {}
    for epoch in range((start or 0) + 1, cfg.epochs + 1):
        model.train()
        if cfg.freeze:
            model.encoder.eval()  # frozen: batch statistics stay those of pretraining
        total, count = 0.0, 0
        batches: Any = train
        if progress:
            import sys

            from tqdm import tqdm

            batches = tqdm(train, desc=f"{cfg.task} epoch {epoch}/{cfg.epochs}", unit="batch", leave=False, file=sys.stderr)
        for x, y in batches:
            loss = loss_fn(model(x), y)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total, count = total + loss.item() * len(x), count + len(x)
        model.eval()
        preds, targets = [], []
        with torch.no_grad():
            for x, y in val:
                preds.append(model(x).numpy())
                targets.append(y.numpy())
        result = metrics(np.concatenate(preds), np.concatenate(targets))
        row = {"epoch": epoch, f"train_{cfg.loss}": total / max(count, 1), **result, **baseline}
        rows.append(row)
        write_csv_atomic(out / "metrics.csv", rows, list(row))
        ckpt.save_checkpoint(folder, epoch, model, {"config": asdict(cfg), "task": cfg.task, "modality": "rgb", "width": width},
                             {"optimizer": optimizer.state_dict(), "step": epoch, "torch_rng": torch.get_rng_state()})
        log(f"epoch {epoch}: " + ", ".join(f"{k} {v:.4f}" for k, v in row.items() if k != "epoch" and k not in baseline))
    if not rows:
        raise ValueError(f"{out}: no epoch was trained (epochs {cfg.epochs})")
    plot_curves(rows, "epoch", [k for k in rows[0] if k != "epoch"], out / "curves.png")
    metric_names = [k for k in rows[-1] if k.startswith("val_")]
    primary = metric_names[-1]  # racing: val_l1; drone: val_mae_mean
    best = min(rows, key=lambda r: float(r[primary]))
    last = {k: float(rows[-1][k]) for k in metric_names}
    return {**last, **baseline, f"best_{primary}": float(best[primary]), "best_epoch": float(best["epoch"]),
            "last_epoch": float(rows[-1]["epoch"])}


def constant_baseline(train_clips: list[Any], val_clips: list[Any], metrics: Callable[[np.ndarray, np.ndarray], dict[str, float]],
                      normalize: Callable[[np.ndarray], np.ndarray] | None, loss: str) -> dict[str, float]:
    """The validation metrics of always predicting one value: the training targets' median (the
    best constant under L1) or mean (under MSE), as ``const_<metric>``."""
    def targets(cs: list[Any]) -> np.ndarray:
        y = np.array([c[-1].target for c in cs], np.float32)
        return normalize(y) if normalize is not None else y

    y_train, y_val = targets(train_clips), targets(val_clips)
    constant = np.median(y_train, axis=0) if loss == "l1" else y_train.mean(axis=0)
    return {f"const_{k}": v for k, v in metrics(np.tile(constant, (len(y_val), 1)), y_val).items()}


def mean_std(values: list[float]) -> tuple[float, float]:
    m = sum(values) / len(values)
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / max(len(values) - 1, 1))
