"""Visual odometry on flow (docs/reference.md, section 6.3): a flow encoder + pose head regresses the motion of each
frame pair in the NED body frame; at test time the motions are chained into a trajectory and
scored with the KITTI metric (``compass.metrics``).

Targets: translation / 0.13 made unit-length (monocular scale is unobservable), rotation vector
/ 0.013; loss = (L1 of the unit translations + L1 of the rotations) / 2. Inputs: the loader's flow
resized to the input size (its vectors scaled with the size, unlike the reference code) times
0.05 (PWC-Net's scale). Sequences with images but no flow get OpenCV's DIS optical flow (``compass.data.flow``).

Selection: with validation sequences (``val``, KITTI's 08 in the experiments), every checkpoint
is scored by its loss on their frame pairs, the best one is kept, and the test sequences are
scored once, with it. Without them the last step's weights are scored.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from compass import checkpoint as ckpt
from compass.data.flow import available_streams, write_flow
from compass.data.loader import LoaderConfig, TorchClipLoader, open_dataset
from compass.geometry import matrix_to_rotvec, quat_to_matrix, rotvec_to_matrix
from compass.inference import VO_FLOW_SCALE
from compass.loop import Loop
from compass.metrics.kitti import evaluate
from compass.metrics.trajectory import T, chain, to_kitti_lines, to_tum_lines
from compass.plots import plot_trajectory
from compass.runs import RunFolder, parse_resume
from compass.training import Precision, checkpoint_state, fast_layout, freeze, make_optimizer, optimiser_step, train_mode
from compass.utils.files import safe_name, write_text_atomic
from compass.utils.provenance import git_commit
from compass.utils.settings import FinetuneSettings, runtime, runtime_settings
from compass.weights import load_encoder

__all__ = ["POSE_NORM", "PoseHead", "VOConfig", "ensure_flow", "run_vo"]

POSE_NORM = (0.13, 0.013)  # translation, rotation


def ensure_flow(root: Path, sequence: str) -> int:
    """Writes DIS flow (:func:`compass.data.flow.dis_flow`) for the pairs of `sequence` under
    `root` that have images but no flow, unless the loader derives its flow from depth and poses
    (a TartanAir trajectory with depth); returns the number of pairs written."""
    (trajectory,) = open_dataset(root, trajectories=[sequence]).trajectories()
    if "flow" in available_streams(trajectory):
        return 0
    return write_flow(root, "dis", [sequence], progress=False, log=lambda _: None)


class PoseHead(nn.Module):
    """Two MLPs on the pooled flow features: translation and rotation (256 -> 128 -> 32 -> 3)."""

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        dim = int(getattr(encoder, "feature_dim"))

        def mlp() -> nn.Sequential:
            return nn.Sequential(nn.Linear(dim, 128), nn.ReLU(inplace=True), nn.Linear(128, 32),
                                 nn.ReLU(inplace=True), nn.Linear(32, 3))

        self.translation, self.rotation = mlp(), mlp()

    def forward(self, flow: torch.Tensor) -> torch.Tensor:
        f = self.encoder(flow).mean(dim=(2, 3, 4))
        return torch.cat([self.translation(f), self.rotation(f)], dim=1)


def ned_motions(poses_cam: np.ndarray) -> np.ndarray:
    """Motions P_i^-1 P_{i+1} of camera-frame poses, in the NED body frame, as (N-1, 6) t + rotvec."""
    m = np.linalg.inv(poses_cam[:-1]) @ poses_cam[1:]
    m = T @ m @ np.linalg.inv(T)
    return np.concatenate([m[:, :3, 3], matrix_to_rotvec(m[:, :3, :3])], axis=1)


def vo_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(L1 of unit translations + L1 of normalised rotations) / 2 (docs/reference.md, section 6.3)."""
    t_hat = pred[:, :3] / pred[:, :3].norm(dim=1, keepdim=True).clamp_min(1e-6)
    t = target[:, :3] / target[:, :3].norm(dim=1, keepdim=True).clamp_min(1e-6)
    loss: torch.Tensor = 0.5 * ((t_hat - t).abs().mean() + (pred[:, 3:] - target[:, 3:] / POSE_NORM[1]).abs().mean())
    return loss


@dataclass(frozen=True)
class VOConfig(FinetuneSettings):
    """One visual-odometry run (config.json); the settings every fine-tuning run has are
    :class:`compass.utils.settings.FinetuneSettings`'.

    Attributes:
        data: A KITTI-layout root.
        train, test: Sequences trained on and scored once.
        val: Sequences each checkpoint is scored on, the best chosen (none: the last step's).
        size: Flow input (H, W).
        steps: Optimiser steps (a resumed run may go on to more).
        save_every: Steps between checkpoints.
    """

    data: str
    train: tuple[str, ...]
    test: tuple[str, ...]
    val: tuple[str, ...] = ()
    size: tuple[int, int] = (64, 192)
    steps: int = runtime(200)
    lr: float = 2e-4
    save_every: int = runtime(100)


def check_sequences(root: Path, cfg: VOConfig) -> None:
    """Every sequence the run names is in `root` and has ground-truth poses (VO trains on them and
    is scored against them).

    Raises:
        ValueError: Naming the sequences that are missing or have no poses, and those present.
    """
    every = open_dataset(root, on_error="skip").trajectories()
    # A sequence by its full id (office/Easy/P000) or, where that is unique, its last part (00, P000).
    lasts = [str(t["id"]).split("/")[-1] for t in every]
    found = {str(t["id"]): t for t in every} | {last: t for last, t in zip(lasts, every) if lasts.count(last) == 1}
    named = {"--train": cfg.train, "--val": cfg.val, "--test": cfg.test}
    missing = [f"{flag} {seq}" for flag, seqs in named.items() for seq in seqs if seq not in found]
    unposed = sorted({seq for seqs in named.values() for seq in seqs if seq in found and not found[seq]["num_poses"]})
    if missing or unposed:
        posed = sorted(str(t["id"]) for t in every if t["num_poses"])
        what = "; ".join(filter(None, [
            f"not in the data: {', '.join(missing)}" if missing else "",
            f"no ground-truth poses (poses/SEQ.txt, or pose_left.txt): {', '.join(unposed)}" if unposed else ""]))
        raise ValueError(f"{root}: visual odometry needs every named sequence with its poses; {what}. Sequences with "
                         f"poses here: {', '.join(posed) or 'none'}; name them with --train, --val and --test")


def _poses(ds: Any, index: int) -> np.ndarray:
    """Trajectory `index`'s poses as 4x4 matrices in the camera-frame convention (KITTI's: x right,
    y down, z forward); a TartanAir trajectory's NED poses are turned into it, so that motions,
    estimates and scores are the same computation for either layout."""
    rows = np.array(ds.poses(index))
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :3], out[:, :3, 3] = quat_to_matrix(rows[:, 3:]), rows[:, :3]
    if ds.trajectories()[index]["pose_frame"] == "ned":
        out = np.linalg.inv(T) @ out @ T
    return out


class VORun(Loop):
    """A VO run as it trains (built by :func:`run_vo`): a step per batch of frame pairs; every
    ``save_every`` steps (and at the last) a checkpoint, scored on the validation pairs, the best
    step kept and named in ``best.json``."""

    def __init__(self, cfg: VOConfig, precision: Precision, model: PoseHead, optimizer: torch.optim.Optimizer,
                 loader: TorchClipLoader, motions: dict[int, np.ndarray], folder: RunFolder, meta: dict[str, Any],
                 step: int, bar: Any = None) -> None:
        super().__init__(folder, model, step, cfg.steps, "val_loss", folder.metrics(), bar)
        self.cfg, self.precision, self.net, self.optimizer = cfg, precision, model, optimizer
        self.loader, self.motions, self.meta = loader, motions, meta
        self.val: TorchClipLoader | None = None  # the validation pairs
        self.val_motions: dict[int, np.ndarray] = {}

    def items(self) -> TorchClipLoader:
        train_mode(self.net, self.net.encoder if self.cfg.freeze else None)
        return self.loader

    def train(self, batch: dict[str, Any]) -> dict[str, Any]:
        flow = batch["flow"][:, 0]  # (B, 2, 1, H, W)
        target = _targets(batch, self.motions, self.precision.device)
        loss = optimiser_step(self.optimizer, self.precision, lambda: vo_loss(self.net(flow).float(), target))
        return {"loss": loss.item(), "val_loss": ""}

    def checkpoint_due(self) -> bool:
        return bool(self.cfg.save_every) and self.count % self.cfg.save_every == 0

    def score(self, row: dict[str, Any], due: bool) -> dict[str, Any]:
        """The row, with the validation loss at each checkpoint (what the best step is chosen by)."""
        if due and self.val is not None:
            row["val_loss"] = _val_loss(self.net, self.val, self.val_motions, self.precision)
            train_mode(self.net, self.net.encoder if self.cfg.freeze else None)
        return row

    def state(self) -> dict[str, Any]:
        return checkpoint_state(self.count, self.optimizer, loader=self.loader)

    def sidecar(self) -> dict[str, Any]:
        return self.meta


def run_vo(cfg: VOConfig, out: Path, log: Any = print, resume: str | int | bool = "auto",
           progress: bool = False) -> dict[str, Any]:
    """Trains on `cfg.train` sequences for `cfg.steps` steps, then evaluates each test sequence
    (per-frame scale, both protocols); returns the results per sequence. `resume` as for
    :class:`compass.runs.RunFolder` (``auto`` continues a run of the same settings in `out`)."""
    torch.manual_seed(cfg.seed)
    root = Path(cfg.data)
    check_sequences(root, cfg)
    for seq in (*cfg.train, *cfg.val, *cfg.test):
        if ensure_flow(root, seq):
            log(f"sequence {seq}: no flow files, wrote DIS optical flow")
    train_ds = open_dataset(root, trajectories=list(cfg.train))
    motions = {i: ned_motions(_poses(train_ds, i)) for i in range(len(train_ds))}
    val_ds = open_dataset(root, trajectories=list(cfg.val)) if cfg.val else None
    precision = Precision.choose(cfg.device, cfg.amp)
    device = precision.device
    loader = TorchClipLoader(train_ds, _pairs(cfg, batch_size=cfg.batch_size, seed=cfg.seed), device=device,
                             pin_memory=device.type == "cuda")
    encoder, width = load_encoder(cfg.checkpoint, "flow", cfg.width)
    model = fast_layout(PoseHead(encoder).to(device), device)
    if cfg.freeze:
        freeze(model.encoder)
    optimizer = make_optimizer(model, cfg.lr)
    folder = RunFolder(out, "step", asdict(cfg), runtime_settings(cfg), cfg.keep_last, log=log)
    state = folder.resume(resume, model, optimizer, loader)
    step = int(state["step"]) if state is not None else 0
    if state is not None:
        log(f"resumed at step {step}")
    folder.begin(step, fresh=parse_resume(resume) == "none")
    log(f"compass.finetune vo: {'frozen encoder, head trained' if cfg.freeze else 'full fine-tuning'}; "
        f"encoder from {cfg.checkpoint or 'scratch'} (width {width}); {loader.num_clips} training pairs on {device}")
    meta = {"task": "vo", "modality": "flow", "width": width, "git": git_commit()}
    r = VORun(cfg, precision, model, optimizer, loader, motions, folder, meta, step,
              folder.progress(cfg.steps, step, "vo", progress))
    if val_ds is not None:
        r.val = TorchClipLoader(val_ds, _pairs(cfg, batch_size=64, shuffle=False, drop_last=False), device=device)
        r.val_motions = {i: ned_motions(_poses(val_ds, i)) for i in range(len(val_ds))}
    try:
        r.run()
    finally:
        folder.close()
    best = r.best()
    chosen = best[0] if best else r.count
    if chosen != r.count:
        model.load_state_dict(ckpt.load_weights(folder.weights(chosen)))
    results: dict[str, Any] = {
        "checkpoint": cfg.checkpoint or "scratch (random initialisation)",
        "weights": str(folder.weights(chosen)),
        "chosen": f"step {chosen}, the least validation loss on {','.join(cfg.val)} ({best[1]:.4f})" if best
        else f"the last step ({chosen}); no validation sequences",
        "scale": "per-frame (each step rescaled to the ground truth's step length)",
        "train_loss_first": r.rows[0]["loss"], "train_loss_last": r.rows[-1]["loss"],
    }
    model.eval()
    for seq in cfg.test:
        results[seq] = _score_sequence(model, root, seq, cfg, out, log, device)
    write_text_atomic(out / "results.json", json.dumps(results, indent=1) + "\n")
    return results


def _targets(batch: dict[str, Any], motions: dict[int, np.ndarray], device: torch.device) -> torch.Tensor:
    """The normalised motion of each frame pair of `batch` (translation / POSE_NORM[0])."""
    frames = batch["frames"][:, 0, 0].tolist()  # metadata: small, moved back once
    target = np.stack([motions[int(t)][int(f)] for t, f in zip(batch["traj_index"].tolist(), frames)])
    target_t = torch.from_numpy(target.astype(np.float32))
    target_t[:, :3] /= POSE_NORM[0]
    return target_t.to(device)


def _val_loss(model: nn.Module, val: TorchClipLoader, motions: dict[int, np.ndarray], precision: Precision) -> float:
    """The mean loss over every validation pair (what the checkpoint is chosen by)."""
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in val:
            with precision.autocast():
                pred = model(batch["flow"][:, 0])
            n = len(pred)
            total += float(vo_loss(pred.float(), _targets(batch, motions, precision.device))) * n
            count += n
    return round(total / max(count, 1), 6)


def _pairs(cfg: VOConfig, **kwargs: Any) -> LoaderConfig:
    """The loader settings of VO: single flow frames (frame pairs) at the input size, PWC-Net's scale."""
    return LoaderConfig(modalities=("flow",), num_blocks=1, start_step=1, size=cfg.size, flow_scale=VO_FLOW_SCALE,
                        allow_overlap=True, num_threads=cfg.threads, **kwargs)


def _score_sequence(model: nn.Module, root: Path, seq: str, cfg: VOConfig, out: Path, log: Any,
                    device: torch.device) -> dict[str, Any]:
    """Predicts the motions of test sequence `seq`, writes them (``estimate_SEQ_motion.txt``, NED
    ``tx ty tz rx ry rz`` per frame pair, up to scale) and the scored trajectory (per-frame scale,
    KITTI camera frame: ``estimate_SEQ_kitti.txt`` and ``estimate_SEQ_tum.txt``), plots it, and
    scores it in both protocols. ``python -m compass.eval kitti GT estimate_SEQ_motion.txt
    --est-format motion --align per-frame --protocol P`` gives the same numbers."""
    ds = open_dataset(root, trajectories=[seq])  # every stream indexed: flow may be derived from depth
    gt = _poses(ds, 0)
    name = safe_name(seq)  # office/Easy/P000 -> office_Easy_P000
    test = TorchClipLoader(ds, _pairs(cfg, batch_size=1, shuffle=False), device=device)
    preds = []
    with torch.no_grad():
        for batch in test:
            preds.append(model(batch["flow"][:, 0])[0].float().cpu().numpy())
    pred = np.array(preds)
    motion = np.concatenate([pred[:, :3] * POSE_NORM[0], pred[:, 3:] * POSE_NORM[1]], axis=1)
    write_text_atomic(out / f"estimate_{name}_motion.txt", "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in motion))
    m = np.tile(np.eye(4), (len(motion), 1, 1))
    m[:, :3, 3] = motion[:, :3]
    m[:, :3, :3] = rotvec_to_matrix(motion[:, 3:])
    est_cam = np.linalg.inv(T) @ chain(m) @ T  # NED motions -> camera-frame poses
    n = len(est_cam)
    # Frame i's time, for the flow i -> i+1 (derived flow has its depth frames' times).
    clock = "flow" if "flow" in ds.trajectories()[0]["streams"] else "depth"
    starts = np.asarray(ds.stream_times(0, clock))[: n - 1]
    period = float(np.median(np.diff(starts))) if len(starts) > 1 else 0.1
    times = np.append(starts, starts[-1] + period)
    seq_result: dict[str, Any] = {"frames": n, "motions": f"estimate_{name}_motion.txt",
                                  "estimate": f"estimate_{name}_kitti.txt", "estimate_tum": f"estimate_{name}_tum.txt"}
    for protocol in ("devkit", "reference"):
        # (A sequence under 100 m gets t_rel None with a note, and its ATE and RPE.)
        r = evaluate(gt[:n], est_cam, protocol, "per-frame")
        scored = r.pop("estimate")
        r.pop("gt")
        seq_result[protocol] = r
    write_text_atomic(out / f"estimate_{name}_kitti.txt", to_kitti_lines(scored))
    write_text_atomic(out / f"estimate_{name}_tum.txt", to_tum_lines(scored, times))
    plot_trajectory(np.linalg.inv(gt[0]) @ gt[:n], scored, out / f"trajectory_{name}.png", f"sequence {seq}",
                    "estimate (per-frame scale)")
    log(f"sequence {seq}: " + json.dumps({k: v for k, v in seq_result.items() if k in ("devkit", "reference")}))
    return seq_result
