"""Fine-tuning of a regression task (``racing``, ``drone``): an encoder from a checkpoint (ours,
a fine-tuned one, or the reference layout) or from scratch, a two-layer MLP head on the pooled
features, L1 or MSE, per-epoch validation against the constant predictor, the epoch chosen on
validation and scored once on the test part, CSV metrics, atomic checkpoints with retention,
resume, curves; and the scoring of a saved model (:func:`evaluate`, :func:`predict`).

Selection never sees the test part: the per-epoch rows of metrics.csv hold training and
validation numbers only, the best epoch is chosen from them, and only then are that epoch's
weights scored on the test clips (``test_*`` in the result and in ``best.json``).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from compass import checkpoint as ckpt
from compass.data.annotations import Frame
from compass.data.clips import ClipBatches, split_clips
from compass.data.clips import annotated_clips as read_clips
from compass.loop import Loop
from compass.models.heads import RegressionModel
from compass.plots import plot_curves
from compass.runs import RunFolder, parse_resume
from compass.tasks import RegressionTask, get_task
from compass.training import Precision, checkpoint_state, fast_layout, freeze, make_optimizer, optimiser_step, progress, train_mode
from compass.utils.dist import pick_device
from compass.utils.files import write_json_atomic
from compass.utils.provenance import git_commit
from compass.utils.settings import FinetuneSettings, runtime, runtime_settings
from compass.weights import load_encoder, load_finetuned

__all__ = ["RegressionConfig", "TaskRun", "annotated_clips", "evaluate", "predict", "run"]


@dataclass(frozen=True)
class RegressionConfig(FinetuneSettings):
    """One fine-tuning run (saved as config.json and in every checkpoint's sidecar); the
    settings every fine-tuning run has (checkpoint, freeze, width, batch size, threads, seed,
    device, amp, checkpoints kept) are :class:`compass.utils.settings.FinetuneSettings`'.

    Attributes:
        task: ``racing`` or ``drone``.
        data: The set's folder.
        split: Which of the task's annotation pairs (racing: ``seen``/``unseen``).
        size: Input (H, W).
        epochs: Training epochs (a resumed run may go on to more).
        crop_scale: Random-resized-crop area range for training; (1, 1) is none.
        lr_milestones: Epochs after which the learning rate drops by 10.
        data_fraction: Share of the training clips used (a seeded random subset).
        max_train_clips: Keep the first N training clips (the reference racing code: 6500).
        val_every: Epochs between validations (and checkpoints; always at the last epoch): a
            run on a share of the labels with proportionally more epochs validates at the same
            optimiser steps as one on all of them. The training loss logged is the mean over
            the epochs since the last validation.
    """

    task: str
    data: str
    split: str
    size: tuple[int, int] = (64, 64)
    epochs: int = runtime(5)
    lr: float = 1e-3
    lr_milestones: tuple[int, ...] = ()
    loss: str = "l1"
    crop_scale: tuple[float, float] = (1.0, 1.0)
    data_fraction: float = 1.0
    max_train_clips: int | None = None
    val_every: int = 1


def predictions(model: nn.Module, batches: ClipBatches, precision: Precision) -> np.ndarray:
    """The model's outputs for every clip of `batches`, in the clips' order."""
    out = np.full((len(batches.clips), int(batches.targets.shape[1])), np.nan, np.float32)
    model.eval()
    with torch.no_grad():
        for x, _, index in batches:
            with precision.autocast():
                y = model(x.to(precision.device, non_blocking=True))
            out[index] = y.float().cpu().numpy()
    return out


def annotated_clips(root: Path, ann: str, task: RegressionTask, require_target: bool = True) -> list[Sequence[Frame]]:
    """The task's clips of the annotation file `ann` in `root`."""
    return read_clips(root, ann, task.target, task.clip_len, require_target)


@dataclass
class _Data:
    """A fine-tuning run's clips: the training, validation and test batches, and the constant
    predictor's validation and test metrics."""

    train: ClipBatches
    val: ClipBatches
    test: ClipBatches
    baseline: dict[str, float]

    def close(self) -> None:
        self.train.close()
        self.val.close()
        self.test.close()


def run(cfg: RegressionConfig, out: Path, resume: str | int | bool = "auto", log: Callable[[str], None] = print,
        progress: bool = False) -> dict[str, float]:
    """Trains and validates; returns the last epoch's validation metrics, the best epoch's by the
    task's primary validation metric (``best_<metric>``, ``best_epoch``), that epoch's test
    metrics (``test_<metric>``, scored once, after training), and those of the constant predictor
    on both parts (``const_val_<metric>``, ``const_test_<metric>``: the training targets' median
    under L1, their mean under MSE, the best constant for each loss), which needs no learning and
    says what the numbers mean.
    `resume`: ``auto`` (continue the run in `out` when its settings are these), ``none`` (start
    afresh there) or an epoch (see :class:`compass.runs.RunFolder`)."""
    task = get_task(cfg.task)
    if cfg.split not in task.annotations:
        raise ValueError(f"{cfg.task}: unknown split {cfg.split!r} (expected {', '.join(task.annotations)})")
    torch.manual_seed(cfg.seed)
    precision = Precision.choose(cfg.device, cfg.amp)
    encoder, width = load_encoder(cfg.checkpoint, "rgb", cfg.width)
    model = fast_layout(RegressionModel(encoder, task.outputs).to(precision.device), precision.device)
    if cfg.freeze:
        freeze(model.encoder)
    data = _open_data(cfg, task, log)
    log(f"compass.finetune {cfg.task}: {'frozen encoder, head trained' if cfg.freeze else 'full fine-tuning'}; "
        f"encoder from {cfg.checkpoint or 'scratch (random initialisation)'} (width {width}); "
        f"{len(data.train.clips)} training, {len(data.val.clips)} validation, {len(data.test.clips)} test clips; "
        f"{cfg.size[1]}x{cfg.size[0]} on {precision.device}")
    optimizer = make_optimizer(model, cfg.lr)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, list(cfg.lr_milestones), gamma=0.1)
    folder = RunFolder(out, "epoch", asdict(cfg), runtime_settings(cfg), cfg.keep_last, log=log)
    state = folder.resume(resume, model, optimizer, hint="pass another --out, or --resume none to start afresh there")
    start = int(state["step"]) if state is not None else 0
    if state is not None:
        if "scheduler" in state:
            scheduler.load_state_dict(state["scheduler"])
        log(f"resumed after epoch {start}")
    fresh = parse_resume(resume) == "none"
    folder.begin(start, fresh)  # only once this run owns the folder
    if fresh:
        (out / "best.json").unlink(missing_ok=True)
    meta = {"task": cfg.task, "modality": "rgb", "width": width, "git": git_commit()}
    r = TaskRun(cfg, task, model, data, optimizer, scheduler, precision, folder, start, meta, log, progress,
                state.get("pending_losses") if state is not None else None)
    try:
        r.run()
        summary = _summary(r.rows, out, task, data.baseline, cfg.epochs)
        summary |= _score_test(folder, model, data.test, precision, task, int(summary["best_epoch"]), log)
    finally:
        data.close()
        folder.close()
    return summary


class TaskRun(Loop):
    """A fine-tuning run as it trains (built by :func:`run`): an epoch per unit; every
    ``val_every`` epochs (and at the last) validation, a metrics row, a checkpoint and the best
    epoch in ``best.json``. A signal stops the run after the epoch in progress."""

    def __init__(self, cfg: RegressionConfig, task: RegressionTask, model: RegressionModel, data: _Data,
                 optimizer: torch.optim.Optimizer, scheduler: Any, precision: Precision, folder: RunFolder,
                 start: int, meta: dict[str, Any], log: Callable[[str], None], show: bool,
                 pending: list[float] | None = None) -> None:
        super().__init__(folder, model, start, cfg.epochs, task.primary_metric, folder.metrics())
        self.cfg, self.task, self.net, self.data = cfg, task, model, data
        self.optimizer, self.scheduler, self.precision = optimizer, scheduler, precision
        self.meta, self.log, self.show = meta, log, show
        self.loss_fn = nn.L1Loss() if cfg.loss == "l1" else nn.MSELoss()
        self.pending = list(pending or [])  # the training losses of the epochs since the last validation
        self.result: dict[str, float] = {}

    def items(self) -> list[int]:
        return [self.count + 1]  # one epoch a pass

    def train(self, epoch: int) -> dict[str, Any]:
        lr = self.optimizer.param_groups[0]["lr"]
        self.pending.append(train_one_epoch(self.net, self.data.train, self.optimizer, self.loss_fn, self.precision,
                                            self.cfg, epoch, self.show))
        self.scheduler.step()
        return {"lr": lr}

    def checkpoint_due(self) -> bool:
        return self.count % self.cfg.val_every == 0

    def score(self, row: dict[str, Any], due: bool) -> dict[str, Any] | None:
        self.result = {}
        if not due:
            return None  # validated, and logged, every val_every epochs and at the last
        train_loss, self.pending = float(np.mean(self.pending)), []
        self.result = self.task.score(predictions(self.net, self.data.val, self.precision), self.data.val.targets, "val")
        return {**row, f"train_{self.cfg.loss}": train_loss, **self.result,
                **{k: v for k, v in self.data.baseline.items() if k.startswith("const_val_")}}

    def report(self, row: dict[str, Any]) -> None:
        self.log(f"epoch {self.count}: " + ", ".join(f"{k} {v:.4f}" for k, v in row.items()
                                                     if k != "epoch" and k not in self.data.baseline))

    def state(self) -> dict[str, Any]:
        return checkpoint_state(self.count, self.optimizer, self.scheduler, pending_losses=self.pending)

    def sidecar(self) -> dict[str, Any]:
        return {**self.meta, **self.result}


def _score_test(folder: RunFolder, model: RegressionModel, test: ClipBatches, precision: Precision,
                task: RegressionTask, epoch: int, log: Callable[[str], None]) -> dict[str, float]:
    """The test metrics of the epoch chosen on validation (its weights read back from its
    checkpoint), recorded in ``best.json`` beside the choice."""
    model.load_state_dict(ckpt.load_weights(folder.weights(epoch)))
    scores = task.score(predictions(model, test, precision), test.targets, "test")
    best_file = folder.out / "best.json"
    write_json_atomic(best_file, {**json.loads(best_file.read_text()), **scores})
    log(f"test, at epoch {epoch} (chosen on validation): " + ", ".join(f"{k} {v:.4f}" for k, v in scores.items()))
    return scores


def _open_data(cfg: RegressionConfig, task: RegressionTask, log: Callable[[str], None]) -> _Data:
    """The run's training clips (its data fraction, its first `max_train_clips`) and validation
    clips as batches, and the constant predictor's metrics (logged)."""
    root = Path(cfg.data)
    parts = split_clips(root, task.annotations[cfg.split], task.target, task.clip_len)
    if parts.note:
        log(parts.note)
    train_clips, val_clips, test_clips = parts.train, parts.val, parts.test
    if cfg.data_fraction < 1.0:
        keep = np.random.default_rng(cfg.seed).permutation(len(train_clips))[: max(1, round(cfg.data_fraction * len(train_clips)))]
        train_clips = [train_clips[i] for i in sorted(keep)]
    if cfg.max_train_clips is not None:
        train_clips = train_clips[: cfg.max_train_clips]
    if not train_clips or not val_clips or not test_clips:
        raise ValueError(f"{root}: no clips of {task.clip_len} valid frames in one of "
                         f"{', '.join(task.annotations[cfg.split])} (training, validation, test)")
    baseline = {**constant_baseline(train_clips, val_clips, task, cfg.loss, "val"),
                **constant_baseline(train_clips, test_clips, task, cfg.loss, "test")}
    log("constant predictor (no learning): " + ", ".join(f"{k[6:]} {v:.4f}" for k, v in baseline.items()))
    train = ClipBatches(root, train_clips, cfg.size, cfg.batch_size, shuffle=True, seed=cfg.seed,
                        crop_scale=cfg.crop_scale, threads=cfg.threads, outputs=task.outputs, to_model=task.to_model)
    val, test = (ClipBatches(root, c, cfg.size, cfg.batch_size, threads=cfg.threads, outputs=task.outputs,
                             to_model=task.to_model) for c in (val_clips, test_clips))
    return _Data(train, val, test, baseline)


def _summary(rows: list[dict[str, Any]], out: Path, task: RegressionTask, baseline: dict[str, float],
             epochs: int) -> dict[str, float]:
    """Plots the curves; returns the last epoch's validation metrics, the best epoch's, and the
    constant predictor's."""
    if not rows:
        raise ValueError(f"{out}: no epoch was trained (epochs {epochs})")
    plot_curves(rows, "epoch", [k for k in rows[0] if k not in ("epoch", "lr")], out / "curves.png")
    primary = task.primary_metric
    best_row = min(rows, key=lambda r: float(r[primary]))
    last = {k: float(v) for k, v in rows[-1].items() if k.startswith("val_")}
    return {**last, **baseline, f"best_{primary}": float(best_row[primary]), "best_epoch": float(best_row["epoch"]),
            "last_epoch": float(rows[-1]["epoch"])}


def train_one_epoch(model: RegressionModel, batches: ClipBatches, optimizer: torch.optim.Optimizer, loss_fn: nn.Module,
                    precision: Precision, cfg: RegressionConfig, epoch: int, show: bool) -> float:
    """One pass over the training clips; returns the mean loss."""
    train_mode(model, model.encoder if cfg.freeze else None)
    batches.set_epoch(epoch - 1)
    bar = progress(len(batches), desc=f"{cfg.task} epoch {epoch}/{cfg.epochs}", unit="batch", enabled=show, leave=False)
    total, count = 0.0, 0
    for x, y, _ in batches:
        x, y = x.to(precision.device, non_blocking=True), y.to(precision.device, non_blocking=True)
        loss = optimiser_step(optimizer, precision, lambda: loss_fn(model(x).float(), y))
        total, count = total + loss.item() * len(x), count + len(x)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return total / max(count, 1)


def constant_baseline(train_clips: Sequence[Sequence[Frame]], val_clips: Sequence[Sequence[Frame]], task: RegressionTask,
                      loss: str, part: str = "val") -> dict[str, float]:
    """The metrics on `val_clips` (the `part` scored) of always predicting one value: the
    training targets' median (the best constant under L1) or mean (under MSE), as
    ``const_<part>_<metric>``."""
    def targets(cs: Sequence[Sequence[Frame]]) -> np.ndarray:
        return task.to_model(np.array([c[-1].target for c in cs], np.float32))

    y_train, y_val = targets(train_clips), targets(val_clips)
    constant = np.median(y_train, axis=0) if loss == "l1" else y_train.mean(axis=0)
    return {f"const_{k}": v for k, v in task.score(np.tile(constant, (len(y_val), 1)), y_val, part).items()}


def heldout_file(root: Path, task: RegressionTask, split: str) -> str:
    """The annotation file a trained model is scored on by default: the split's test file, or
    its validation file where the set ships no test file (the reference drone set).

    Raises:
        ValueError: An unknown split.
    """
    if split not in task.annotations:
        raise ValueError(f"--split {split!r}: {task.name} has the splits {', '.join(task.annotations)}")
    _, val, test = task.annotations[split]
    return test if (root / test).is_file() or not (root / val).is_file() else val


def _score_clips(path: str | Path, data: Path, ann: str | None, split: str | None, device: str, threads: int,
                 batch_size: int, require_target: bool) -> tuple[RegressionTask, list[Sequence[Frame]], ClipBatches,
                                                                 np.ndarray, Path]:
    model, task, config, weights = load_finetuned(path)
    size = tuple(config.get("size", (64, 64)))
    if ann is None:
        ann = heldout_file(Path(data), task, split or str(config.get("split", task.default_split)))
    clip_list = annotated_clips(Path(data), ann, task, require_target)
    if not clip_list:
        raise ValueError(f"{Path(data) / ann}: no clips of {task.clip_len} frames")
    dev = pick_device(device)
    batches = ClipBatches(Path(data), clip_list, (int(size[0]), int(size[1])), batch_size, threads=threads,
                          outputs=task.outputs, to_model=task.to_model)
    try:
        pred = predictions(model.to(dev), batches, Precision(dev, dev.type == "cuda"))
    finally:
        batches.close()
    return task, clip_list, batches, pred, weights


def evaluate(path: str | Path, data: Path, ann: str | None = None, split: str | None = None, device: str = "auto",
             threads: int = 0, batch_size: int = 16) -> dict[str, Any]:
    """Scores a fine-tuned model on an annotated set: the task's metrics (``l1``, ``mae_mean``,
    ...) on `ann`, by default the test annotations of the split it was trained on."""
    task, clip_list, batches, pred, weights = _score_clips(path, data, ann, split, device, threads, batch_size, True)
    return {"checkpoint": str(weights), "task": task.name, "clips": len(clip_list),
            "metrics": task.metrics(pred, batches.targets)}


def predict(path: str | Path, data: Path, ann: str | None = None, split: str | None = None, device: str = "auto",
            threads: int = 0, batch_size: int = 16) -> tuple[list[dict[str, Any]], Path]:
    """A fine-tuned model's predictions for every clip of an annotation file (frames need no
    target); one row per clip: video, the last frame's image and timestamp, each output in the
    target's own units (and the annotated target, where there is one)."""
    task, clip_list, batches, pred, weights = _score_clips(path, data, ann, split, device, threads, batch_size, False)
    raw = task.to_raw(pred)
    rows: list[dict[str, Any]] = []
    for k, clip in enumerate(clip_list):
        last = clip[-1]
        row: dict[str, Any] = {"video": last.video, "image": last.image, "timestamp": last.timestamp}
        row |= {f"pred_{c}": float(v) for c, v in zip(task.columns, raw[k])}
        if last.target:
            row |= {f"true_{c}": float(v) for c, v in zip(task.columns, last.target)}
        rows.append(row)
    return rows, weights
