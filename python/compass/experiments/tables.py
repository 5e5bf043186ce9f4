"""The paper's comparisons on the built-in world: each experiment runs its jobs through a
:class:`~compass.experiments.workspace.Workspace` and returns a :class:`Report` (markdown tables,
PNG figures). Every table has a row that needs no learning, and the paper's figures beside ours
where the paper gives them."""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from compass.experiments.report import Report
from compass.experiments.workspace import Workspace, settings_key
from compass.finetune.vo import VOConfig, run_vo
from compass.metrics.kitti import evaluate
from compass.metrics.trajectory import read_trajectory
from compass.plots import plot_axes
from compass.tasks.drone import AXES
from compass.utils.stats import mean_std

__all__ = ["PAPER_EXPERIMENTS"]

# Table I of the paper: steering L1, mean +- std over 5 runs (seen, unseen).
PAPER_STEERING = {"scratch": ("0.085 ± 0.019", "0.120 ± 0.009"), "cpc": ("0.037 ± 0.012", "0.101 ± 0.017"),
                  "cmc": ("0.039 ± 0.013", "0.102 ± 0.012"), "joint": ("0.055 ± 0.016", "0.388 ± 0.018"),
                  "disjoint": ("0.039 ± 0.017", "0.131 ± 0.016"), "compass": ("0.041 ± 0.021", "0.071 ± 0.023")}
# Table II of the paper: COMPASS on KITTI 09 and 10 (t_rel %, r_rel deg/100 m).
PAPER_VO = {"09": (2.79, 0.98), "10": (2.41, 1.00)}


def _pm(values: list[float]) -> str:
    m, s = mean_std(values)
    return f"{m:.4f} ± {s:.4f}"


# (row label, preset or None for the constant predictor, graph variant, frozen encoder)
STEERING_ROWS: list[tuple[str, str | None, str, bool]] = [
    ("Constant predictor (training median)", None, "", False),
    ("Scratch", "scratch", "paper", False),
    ("CPC", "cpc", "paper", False),
    ("CMC", "cmc", "paper", False),
    ("JOINT", "joint", "paper", False),
    ("DISJOINT", "disjoint", "paper", False),
    ("RGB-only COMPASS", "rgb", "paper", False),
    ("COMPASS", "compass", "paper", False),
    ("COMPASS, first-release graph (legacy)", "compass", "legacy", False),
    ("Scratch, frozen random encoder", "scratch", "paper", True),
    ("COMPASS, frozen encoder", "compass", "paper", True),
]


def _checkpoint(ws: Workspace, preset: str, variant: str) -> Path | None:
    return None if preset == "scratch" else ws.pretrained(preset, variant)


def steering_table(ws: Workspace) -> Report:
    """Every preset pretrained on the built-in world, its RGB encoder fine-tuned on the racing
    set; L1 on seen and unseen tracks over ``repeats`` runs."""
    report = Report("Steering: pretraining methods on seen and unseen tracks (the paper's Table I)")
    cells: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for label, preset, variant, frozen in STEERING_ROWS:
        if preset is None:
            continue
        checkpoint = _checkpoint(ws, preset, variant)
        for split in ("seen", "unseen"):
            cells[(label, split)] = [ws.finetune("steering-table", "racing", checkpoint, split=split, seed=k, freeze=frozen)
                                     for k in range(ws.scale.repeats)]
    rows = []
    for label, preset, variant, frozen in STEERING_ROWS:
        row = [label]
        for split in ("seen", "unseen"):
            runs = cells.get((label, split)) or cells[(STEERING_ROWS[1][0], split)]
            row.append(_pm([r["const_test_l1" if preset is None else "test_l1"] for r in runs]))
            row.append("—" if preset is None else _pm([r["best_val_l1"] for r in runs]))
        paper = PAPER_STEERING.get(preset or "", ("—", "—")) if variant == "paper" and not frozen else ("—", "—")
        rows.append([row[0], row[1], row[2], paper[0], row[3], row[4], paper[1]])
    report.table(["method", "seen test L1", "seen validation L1", "paper, seen", "unseen test L1",
                  "unseen validation L1", "paper, unseen"], rows,
                 f"Mean ± standard deviation over {ws.scale.repeats} fine-tuning runs (seeds 0..{ws.scale.repeats - 1}); "
                 "each run's epoch is chosen on its validation part (a validation track for unseen) and scored once on "
                 "the test part. Descriptive: `evidence` holds the powered comparison with intervals.")
    return report


def rgb_ablation(ws: Workspace) -> Report:
    """Training and validation L1 per epoch of COMPASS, RGB-only COMPASS and Scratch (unseen
    split: the validation track), mean over ``repeats`` runs."""
    report = Report("Multimodal against RGB-only pretraining: steering curves on unseen tracks")
    methods = [("COMPASS", "compass"), ("RGB-only COMPASS", "rgb"), ("Scratch", "scratch")]
    curves: dict[str, tuple[np.ndarray, np.ndarray, float]] = {}
    for label, preset in methods:
        checkpoint = _checkpoint(ws, preset, "paper")
        runs = [ws.finetune("rgb-ablation", "racing", checkpoint, split="unseen", seed=k) for k in range(ws.scale.repeats)]
        train = np.mean([[r["train_l1"] for r in run["rows"]] for run in runs], axis=0)
        val = np.mean([[r["val_l1"] for r in run["rows"]] for run in runs], axis=0)
        curves[label] = (train, val, float(runs[0]["const_val_l1"]))
    epochs = list(range(1, ws.scale.ft_epochs + 1))
    rows = [[label, *(f"{t:.4f} / {v:.4f}" for t, v in zip(train, val))] for label, (train, val, _) in curves.items()]
    const = next(iter(curves.values()))[2]
    rows.append(["Constant predictor (validation)", *([f"— / {const:.4f}"] * len(epochs))])
    report.table(["method", *(f"epoch {e} train / val L1" for e in epochs)], rows,
                 f"Mean over {ws.scale.repeats} runs.")

    def draw(axes: Any) -> None:
        for label, (train, val, _) in curves.items():
            axes[0].plot(epochs, train, marker="o", label=label)
            axes[1].plot(epochs, val, marker="o", label=label)
        axes[1].axhline(const, color="grey", linestyle="--", label="constant predictor")

    report.figures["rgb-ablation.png"] = lambda png: plot_axes(
        png, [("epoch", "training L1"), ("epoch", "validation L1 (the unseen split's validation track)")], draw)
    return report


def drone_efficiency(ws: Workspace) -> Report:
    """COMPASS and Scratch fine-tuned on shares of the drone training data; per-axis and mean
    velocity error."""

    report = Report("Data efficiency on the drone task")
    results: dict[tuple[str, float], list[dict[str, Any]]] = {}
    for label, preset in (("COMPASS", "compass"), ("Scratch", "scratch")):
        checkpoint = _checkpoint(ws, preset, "paper")
        for fraction in ws.scale.fractions:
            results[(label, fraction)] = [ws.finetune("drone-efficiency", "drone", checkpoint, seed=k, data_fraction=fraction)
                                          for k in range(ws.scale.repeats)]
    rows = []
    for (label, fraction), runs in results.items():
        rows.append([label, f"{100 * fraction:.0f} %", *(_pm([r[f"test_mae_{a}"] for r in runs]) for a in AXES),
                     _pm([r["test_mae_mean"] for r in runs])])
    some = next(iter(results.values()))[0]
    rows.append(["Constant predictor (training mean)", "100 %", *(f"{some[f'const_test_mae_{a}']:.4f}" for a in AXES),
                 f"{some['const_test_mae_mean']:.4f}"])
    report.table(["method", "training data", *(f"MAE {a}" for a in AXES), "mean MAE"], rows,
                 f"Test flights, at the epoch chosen on the validation flight; mean ± standard deviation over "
                 f"{ws.scale.repeats} runs; m/s and rad/s.")

    def draw(axes: Any) -> None:
        xs = [100 * f for f in ws.scale.fractions]
        for label in ("COMPASS", "Scratch"):
            stats = [mean_std([r["test_mae_mean"] for r in results[(label, f)]]) for f in ws.scale.fractions]
            axes[0].errorbar(xs, [m for m, _ in stats], yerr=[s for _, s in stats], marker="o", capsize=3, label=label)
        axes[0].axhline(some["const_test_mae_mean"], color="grey", linestyle="--", label="constant predictor")

    report.figures["drone-efficiency.png"] = lambda png: plot_axes(png, [("training data (%)", "mean velocity error")], draw)
    return report


def visual_odometry(ws: Workspace) -> Report:
    """The COMPASS-pretrained flow encoder against Scratch on the built-in ``kitti`` sequences 09
    and 10 after training on 00-07, the checkpoint chosen on 08; both KITTI protocols, per-frame
    and sim(3) scale; zero motion as the row that needs no learning."""

    report = Report("Visual odometry on the built-in KITTI-layout sequences 09 and 10 (the paper's Table II)")
    data = ws.kitti()
    gt = {seq: read_trajectory(data / "poses" / f"{seq}.txt", "kitti")[0] for seq in ("09", "10")}
    rows = []
    for label, preset in (("COMPASS", "compass"), ("Scratch", "scratch")):
        checkpoint = _checkpoint(ws, preset, "paper")
        scores: dict[tuple[str, str, str], list[float]] = {}
        for k in range(ws.scale.repeats):
            cfg = VOConfig(data=str(data), train=tuple(f"{i:02d}" for i in range(8)), val=("08",), test=("09", "10"),
                           checkpoint=str(checkpoint) if checkpoint else None, width=ws.scale.pre_width,
                           size=ws.scale.kitti.size, steps=ws.scale.vo_steps, seed=k,
                           save_every=max(ws.scale.vo_steps // 2, 1), keep_last=1, device=ws.device)
            # Named by what shapes the result: where it runs (device, threads) does not.
            shaping = {k: v for k, v in asdict(cfg).items() if k not in ("device", "threads")}
            out = ws.root / "vo" / f"{preset}-{settings_key(shaping)}"
            if not (out / "results.json").is_file():
                with contextlib.redirect_stdout(io.StringIO()):
                    run_vo(cfg, out, log=lambda _: None)
                ws.log(f"vo: {label} seed {k} trained {ws.scale.vo_steps} steps")
            for seq in ("09", "10"):
                est, _ = read_trajectory(out / f"estimate_{seq}_motion.txt", "motion")
                n = min(len(est), len(gt[seq]))
                for protocol in ("devkit", "reference"):
                    for scale in ("per-frame", "sim3"):
                        r = evaluate(gt[seq][:n], est[:n], protocol, scale)
                        scores.setdefault((seq, protocol, scale), []).extend([r["t_rel"], r["r_rel"]])
        for (seq, protocol, scale), values in sorted(scores.items()):
            rows.append([label, seq, protocol, scale, _pm(values[0::2]), _pm(values[1::2])])
    for seq in ("09", "10"):
        still = np.tile(np.eye(4), (len(gt[seq]), 1, 1))
        for protocol in ("devkit", "reference"):
            r = evaluate(gt[seq], still, protocol, "none")
            rows.append(["Zero motion (no learning)", seq, protocol, "none", f"{r['t_rel']:.2f}", f"{r['r_rel']:.2f}"])
        rows.append(["Paper, COMPASS (real KITTI)", seq, "reference", "—", f"{PAPER_VO[seq][0]:.2f}", f"{PAPER_VO[seq][1]:.2f}"])
    report.table(["method", "sequence", "protocol", "scale", "t_rel (%)", "r_rel (deg/100 m)"], rows,
                 f"Mean ± standard deviation over {ws.scale.repeats} runs; the paper's row is on real KITTI, "
                 "ours on the built-in world.")
    return report


@dataclass(frozen=True)
class StudyRow:
    """One row of ``pretraining-study``: a method with one setting changed from the scale's.

    Attributes:
        label: What the row changes.
        preset: ``compass`` or ``scratch``.
        pretrain: Overrides of :meth:`Workspace.pretrained` (steps, width, size, world).
        finetune: Overrides of :meth:`Workspace.finetune` (data_fraction, width).
    """

    label: str
    preset: str
    pretrain: dict[str, Any] = field(default_factory=dict)
    finetune: dict[str, Any] = field(default_factory=dict)


def study_rows(ws: Workspace) -> list[StudyRow]:
    """The rows of ``pretraining-study``, from the scale: pretraining length, data, resolution and
    width, and the share of downstream data, each changed alone."""
    s = ws.scale
    h, w = s.pre_size
    return [
        StudyRow("Scratch", "scratch"),
        StudyRow(f"COMPASS ({s.pre_steps} steps, width {s.pre_width}, {w}x{h}: the scale's)", "compass"),
        StudyRow(f"COMPASS, {max(s.pre_steps // 3, 1)} pretraining steps", "compass", {"steps": max(s.pre_steps // 3, 1)}),
        StudyRow(f"COMPASS, {4 * s.pre_steps} pretraining steps", "compass", {"steps": 4 * s.pre_steps}),
        StudyRow(f"COMPASS, a world of {2 * s.world.trajectories} trajectories per environment (twice the data), "
                 f"{4 * s.pre_steps} steps", "compass",
                 {"steps": 4 * s.pre_steps, "world": replace(s.world, trajectories=2 * s.world.trajectories)}),
        StudyRow(f"COMPASS, pretrained at {w // 2}x{h // 2}", "compass", {"size": (h // 2, w // 2)}),
        StudyRow(f"COMPASS, pretrained at {3 * w // 2}x{3 * h // 2}", "compass", {"size": (3 * h // 2, 3 * w // 2)}),
        StudyRow(f"Scratch, width {2 * s.pre_width}", "scratch", finetune={"width": 2 * s.pre_width}),
        StudyRow(f"COMPASS, width {2 * s.pre_width}", "compass", {"width": 2 * s.pre_width}),
        StudyRow("Scratch, 25 % of the racing training data", "scratch", finetune={"data_fraction": 0.25}),
        StudyRow("COMPASS, 25 % of the racing training data", "compass", finetune={"data_fraction": 0.25}),
    ]


def pretraining_study(ws: Workspace) -> Report:
    """What it takes on the built-in world for pretraining to matter: one setting changed at a
    time (pretraining steps, pretraining data, input resolution, encoder width, downstream data),
    each fine-tuned and frozen on unseen racing tracks over ``min(repeats, 3)`` runs."""
    report = Report("What it takes for pretraining to matter: one setting changed at a time (unseen tracks)")
    repeats = min(ws.scale.repeats, 3)
    rows = []
    const: float | None = None
    for row in study_rows(ws):
        checkpoint = None if row.preset == "scratch" else ws.pretrained("compass", "paper", **row.pretrain)
        cells = []
        for frozen in (False, True):
            runs = [ws.finetune("pretraining-study", "racing", checkpoint, split="unseen", seed=k, freeze=frozen, **row.finetune)
                    for k in range(repeats)]
            const = float(runs[0]["const_test_l1"]) if const is None else const  # all the training data's
            cells += [_pm([r["test_l1"] for r in runs]), _pm([r["best_val_l1"] for r in runs])]
        rows.append([row.label, *cells])
    rows.append(["Constant predictor (training median)", *([f"{const:.4f}", "—"] * 2)])
    report.table(["method", "fine-tuned test L1", "fine-tuned validation L1", "frozen test L1",
                  "frozen validation L1"], rows,
                 f"Mean ± standard deviation over {repeats} fine-tuning runs (seeds 0..{repeats - 1}); unseen tracks, "
                 "the epoch chosen on the validation track; "
                 "frozen: the encoder kept as pretrained (for Scratch: random), the head alone trained; each row "
                 "changes one setting of the scale and keeps the rest.")
    return report


# The paper's five comparisons (one-seed demonstrations; the registry adds the evidence experiments).
PAPER_EXPERIMENTS: dict[str, Callable[[Workspace], Report]] = {
    "steering-table": steering_table,
    "rgb-ablation": rgb_ablation,
    "drone-efficiency": drone_efficiency,
    "vo": visual_odometry,
    "pretraining-study": pretraining_study,
}
