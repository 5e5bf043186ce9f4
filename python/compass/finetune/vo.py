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
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from compass import checkpoint as ckpt
from compass.data.flow import write_flow
from compass.data.loader import LoaderConfig, TorchClipLoader, open_dataset
from compass.finetune.task import load_encoder
from compass.metrics.kitti import evaluate
from compass.geometry import matrix_to_rotvec, quat_to_matrix, rotvec_to_matrix
from compass.metrics.trajectory import T, chain, to_kitti_lines, to_tum_lines
from compass.plots import plot_trajectory
from compass.runs import RunFolder, parse_resume
from compass.training import (GracefulStop, Precision, Stopped, checkpoint_state, fast_layout, freeze, make_optimizer,
                              optimiser_step, train_mode)
from compass.utils.files import write_text_atomic
from compass.utils.provenance import git_commit

__all__ = ["POSE_NORM", "PoseHead", "VOConfig", "ensure_flow", "run_vo"]

POSE_NORM = (0.13, 0.013)  # translation, rotation


def ensure_flow(root: Path, sequence: str) -> int:
    """Writes DIS flow (:func:`compass.data.flow.dis_flow`) for the pairs of KITTI-layout
    `sequence` under `root` that have images but no flow; returns the number of pairs written."""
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
class VOConfig:
    data: str
    train: tuple[str, ...]
    test: tuple[str, ...]
    val: tuple[str, ...] = ()  # sequences the checkpoint is chosen on (none: the last step's)
    checkpoint: str | None = None
    freeze: bool = False
    width: float = 0.25
    size: tuple[int, int] = (64, 192)
    batch_size: int = 16
    steps: int = 200
    lr: float = 2e-4
    seed: int = 0
    save_every: int = 100
    keep_last: int = 3  # checkpoints kept (0: all)
    device: str = "auto"
    amp: bool = True  # bfloat16 autocast on CUDA
    threads: int = 0  # loader threads (0: every core)


def check_sequences(root: Path, cfg: VOConfig) -> None:
    """Every sequence the run names is in `root` and has ground-truth poses (VO trains on them and
    is scored against them).

    Raises:
        ValueError: Naming the sequences that are missing or have no poses, and those present.
    """
    found = {str(t["id"]).split("/")[-1]: t for t in open_dataset(root, on_error="skip").trajectories()}
    named = {"--train": cfg.train, "--val": cfg.val, "--test": cfg.test}
    missing = [f"{flag} {seq}" for flag, seqs in named.items() for seq in seqs if seq not in found]
    unposed = sorted({seq for seqs in named.values() for seq in seqs if seq in found and not found[seq]["num_poses"]})
    if missing or unposed:
        posed = sorted(k for k, t in found.items() if t["num_poses"])
        what = "; ".join(filter(None, [
            f"not in the data: {', '.join(missing)}" if missing else "",
            f"no ground-truth poses (poses/SEQ.txt, or pose_left.txt): {', '.join(unposed)}" if unposed else ""]))
        raise ValueError(f"{root}: visual odometry needs every named sequence with its poses; {what}. Sequences with "
                         f"poses here: {', '.join(posed) or 'none'}; name them with --train, --val and --test")


def _poses(ds: Any, index: int) -> np.ndarray:
    rows = np.array(ds.poses(index))
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :3], out[:, :3, 3] = quat_to_matrix(rows[:, 3:]), rows[:, :3]
    return out


# Settings that may change when a run resumes: how long it goes on, how often it saves and what it
# keeps, where it runs.
RUNTIME = ("steps", "save_every", "keep_last", "device", "amp", "threads")


@dataclass
class _Run:
    """What a VO run holds while it trains (built by :func:`run_vo`)."""

    cfg: VOConfig
    precision: Precision
    model: PoseHead
    optimizer: torch.optim.Optimizer
    loader: TorchClipLoader
    motions: dict[int, np.ndarray]  # per training trajectory: the NED motion of each frame pair
    folder: RunFolder
    sidecar: dict[str, Any]
    step: int
    rows: list[dict[str, Any]]
    bar: Any = None
    val: TorchClipLoader | None = None  # the validation pairs
    val_motions: dict[int, np.ndarray] = field(default_factory=dict)
    stop: GracefulStop | None = None

    def best(self) -> tuple[int, float] | None:
        """The step with the least validation loss so far, and that loss."""
        scored = [(int(r["step"]), float(r["val_loss"])) for r in self.rows if r.get("val_loss") not in (None, "")]
        return min(scored, key=lambda s: s[1]) if scored else None

    def save(self) -> None:
        """A checkpoint of this step (the best step's, by validation loss, is always kept)."""
        best = self.best()
        self.folder.save(self.step, self.model, self.sidecar, checkpoint_state(self.step, self.optimizer, loader=self.loader),
                         keep=(best[0],) if best else ())
        if best:
            self.folder.write_best(best[0], "val_loss", best[1])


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
    train_ds = open_dataset(root, trajectories=list(cfg.train), modalities=["flow"])
    motions = {i: ned_motions(_poses(train_ds, i)) for i in range(len(train_ds))}
    val_ds = open_dataset(root, trajectories=list(cfg.val), modalities=["flow"]) if cfg.val else None
    precision = Precision.choose(cfg.device, cfg.amp)
    device = precision.device
    loader = TorchClipLoader(train_ds, _pairs(cfg, batch_size=cfg.batch_size, seed=cfg.seed), device=device,
                             pin_memory=device.type == "cuda")
    encoder, width = load_encoder(cfg.checkpoint, "flow", cfg.width)
    model = fast_layout(PoseHead(encoder).to(device), device)
    if cfg.freeze:
        freeze(model.encoder)
    optimizer = make_optimizer(model, cfg.lr)
    folder = RunFolder(out, "step", asdict(cfg), RUNTIME, cfg.keep_last, log=log)
    state = folder.resume(resume, model, optimizer, loader)
    step = int(state["step"]) if state is not None else 0
    if state is not None:
        log(f"resumed at step {step}")
    folder.begin(step, fresh=parse_resume(resume) == "none")
    log(f"compass.finetune vo: {'frozen encoder, head trained' if cfg.freeze else 'full fine-tuning'}; "
        f"encoder from {cfg.checkpoint or 'scratch'} (width {width}); {loader.num_clips} training pairs on {device}")
    sidecar = {"task": "vo", "modality": "flow", "width": width, "git": git_commit()}
    r = _Run(cfg, precision, model, optimizer, loader, motions, folder, sidecar, step, folder.metrics(),
             folder.progress(cfg.steps, step, "vo", progress))
    if val_ds is not None:
        r.val = TorchClipLoader(val_ds, _pairs(cfg, batch_size=64, shuffle=False, drop_last=False), device=device)
        r.val_motions = {i: ned_motions(_poses(val_ds, i)) for i in range(len(val_ds))}
    try:
        with GracefulStop() as r.stop:
            while r.step < cfg.steps:
                train_one_epoch(r)
        if r.bar is not None:
            r.bar.close()
        r.save()
    finally:
        folder.close()
    best = r.best()
    chosen = best[0] if best else r.step
    if chosen != r.step:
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


def train_one_epoch(r: _Run) -> None:
    """Trains over the loader's next epoch, or up to the run's last step; checkpoints every
    ``save_every`` steps before the last (which :func:`run_vo` saves)."""
    train_mode(r.model, r.model.encoder if r.cfg.freeze else None)
    for batch in r.loader:
        flow = batch["flow"][:, 0]  # (B, 2, 1, H, W)
        target_t = _targets(batch, r.motions, r.precision.device)
        loss = optimiser_step(r.optimizer, r.precision, lambda: vo_loss(r.model(flow).float(), target_t))
        r.step += 1
        due = (r.cfg.save_every and r.step % r.cfg.save_every == 0) or r.step >= r.cfg.steps
        r.rows.append({"step": r.step, "loss": loss.item(), "val_loss": ""})
        if due and r.val is not None:  # every checkpoint is scored on the validation pairs
            r.rows[-1]["val_loss"] = _val_loss(r.model, r.val, r.val_motions, r.precision)
            train_mode(r.model, r.model.encoder if r.cfg.freeze else None)
        r.folder.log_metrics(r.rows[-1])
        if r.bar is not None:
            r.bar.set_postfix(loss=f"{r.rows[-1]['loss']:.3f}")
            r.bar.update(1)
        if due and r.step < r.cfg.steps:
            r.save()
        if r.stop is not None and r.stop.signal and r.step < r.cfg.steps:
            if not due:
                r.save()
            raise Stopped(f"{r.stop.signal}: stopped after step {r.step} of {r.cfg.steps}, checkpoint "
                          f"{r.folder.weights(r.step)}; run the same command again to continue (--resume auto)")
        if r.step >= r.cfg.steps:
            return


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
    return LoaderConfig(modalities=("flow",), num_blocks=1, start_step=1, size=cfg.size, flow_scale=0.05,
                        allow_overlap=True, num_threads=cfg.threads, **kwargs)


def _score_sequence(model: nn.Module, root: Path, seq: str, cfg: VOConfig, out: Path, log: Any,
                    device: torch.device) -> dict[str, Any]:
    """Predicts the motions of test sequence `seq`, writes them (``estimate_SEQ_motion.txt``, NED
    ``tx ty tz rx ry rz`` per frame pair, up to scale) and the scored trajectory (per-frame scale,
    KITTI camera frame: ``estimate_SEQ_kitti.txt`` and ``estimate_SEQ_tum.txt``), plots it, and
    scores it in both protocols. ``python -m compass.eval kitti GT estimate_SEQ_motion.txt
    --est-format motion --align per-frame --protocol P`` gives the same numbers."""
    ds = open_dataset(root, trajectories=[seq], modalities=["flow"])
    gt = _poses(ds, 0)
    test = TorchClipLoader(ds, _pairs(cfg, batch_size=1, shuffle=False), device=device)
    preds = []
    with torch.no_grad():
        for batch in test:
            preds.append(model(batch["flow"][:, 0])[0].float().cpu().numpy())
    pred = np.array(preds)
    motion = np.concatenate([pred[:, :3] * POSE_NORM[0], pred[:, 3:] * POSE_NORM[1]], axis=1)
    write_text_atomic(out / f"estimate_{seq}_motion.txt", "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in motion))
    m = np.tile(np.eye(4), (len(motion), 1, 1))
    m[:, :3, 3] = motion[:, :3]
    m[:, :3, :3] = rotvec_to_matrix(motion[:, 3:])
    est_cam = np.linalg.inv(T) @ chain(m) @ T  # NED motions -> camera-frame poses
    n = len(est_cam)
    starts = np.asarray(ds.stream_times(0, "flow"))[: n - 1]  # frame i's time, for the flow i -> i+1
    period = float(np.median(np.diff(starts))) if len(starts) > 1 else 0.1
    times = np.append(starts, starts[-1] + period)
    seq_result: dict[str, Any] = {"frames": n, "motions": f"estimate_{seq}_motion.txt",
                                  "estimate": f"estimate_{seq}_kitti.txt", "estimate_tum": f"estimate_{seq}_tum.txt"}
    for protocol in ("devkit", "reference"):
        # (A sequence under 100 m gets t_rel None with a note, and its ATE and RPE.)
        r = evaluate(gt[:n], est_cam, protocol, "per-frame")
        scored = r.pop("estimate")
        r.pop("gt")
        seq_result[protocol] = r
    write_text_atomic(out / f"estimate_{seq}_kitti.txt", to_kitti_lines(scored))
    write_text_atomic(out / f"estimate_{seq}_tum.txt", to_tum_lines(scored, times))
    plot_trajectory(np.linalg.inv(gt[0]) @ gt[:n], scored, out / f"trajectory_{seq}.png", f"sequence {seq}",
                    "estimate (per-frame scale)")
    log(f"sequence {seq}: " + json.dumps({k: v for k, v in seq_result.items() if k in ("devkit", "reference")}))
    return seq_result
