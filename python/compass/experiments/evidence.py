"""Evidence that can answer the paper's question: does COMPASS pretraining help a downstream task,
and by how much? The protocol below was written, and committed, before any pretrained method was
run on the world it uses (:mod:`compass.experiments.world`); the experiments apply it as stated.

Protocol
--------
- Question: COMPASS against Scratch (the same network from a random initialisation) on steering
  in an unseen appearance with few labels. Secondary: RGB-only COMPASS against Scratch, and
  COMPASS against RGB-only (multimodal pretraining against RGB alone).
- Baselines (added after the first three methods' results, under the same world, seeds and rule,
  with nothing else changed): the paper's CPC, CMC, JOINT and DISJOINT, each against Scratch and
  COMPASS against each. With eleven comparisons per regime, one decided by chance is to be
  expected now and then; the two-world-seed requirement is what guards against it.
- Data: the evidence world of the scale; racing split ``unseen``: training tracks, one
  validation track, test tracks in the held-out appearance. Label regimes: the world's (5 %,
  20 %, 100 % of the training clips); a downstream seed draws the subset, the same for every
  method.
- Seeds: pretraining seeds 0, 1, 2 per method (Scratch: its random initialisation of that seed,
  with batch-norm statistics from data in the probe); downstream seeds 0..9 per pretraining seed
  for the probe, where a fit takes milliseconds, and 0..4 for fine-tuning, where a run takes
  seconds (the full scale holds each experiment to an hour on two cores). Downstream seed i
  gives every method the same data subset, head initialisation and batch order, so scores pair
  cell by cell.
- Evaluations of every encoder: (a) ``evidence-probe``: a linear probe on frozen features
  (:mod:`compass.linear_probe`: batch-norm statistics re-estimated on the training images, ridge
  penalty chosen on validation), at every label regime; (b) ``evidence-finetune``: full
  fine-tuning at the regimes ``finetune_regimes`` (20 % and 100 %), the learning rate chosen
  per method from ``FT_LRS`` on validation (mean best validation L1 over the pretraining seeds,
  downstream seed 0, 100 % of the labels), the epoch chosen on validation per run. Every regime
  trains for the same number of optimiser steps (the scale's epochs divided by the share of
  labels): fewer labels must not also mean fewer updates.
- Controls: the constant predictor (the subset's median); Scratch's random encoder with
  batch-norm statistics from data; a positive control: an encoder trained with labels (Scratch
  fine-tuned on 100 % of the training clips), probed like the others, which shows the probe can
  see a good representation.
- Score: test L1, scored once per run; nothing that selects reads it.
- Decision rule: :data:`compass.utils.stats.DECISION_RULE`, per world seed, per regime and per
  evaluation; a finding is stated only where it holds on every world seed given (two: 0 and 1).

Per-seed rows go to ``OUT/NAME.csv``, the report with intervals to ``OUT/NAME.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from compass.experiments.world import EVIDENCE_WORLDS, EvidenceWorld
from compass.utils.stats import DECISION_RULE, decide, hierarchical_bootstrap, paired_difference, seed_t_interval

__all__ = ["EVIDENCE_EXPERIMENTS", "FT_LRS", "Protocol", "evidence_finetune", "evidence_probe", "evidence_world"]

FT_LRS = (3e-4, 1e-3, 3e-3)
METHODS = ("scratch", "compass", "rgb", "cpc", "cmc", "joint", "disjoint")
BASELINES = ("cpc", "cmc", "joint", "disjoint")  # the paper's pretraining baselines, added to the protocol second
LABELS = {"scratch": "Scratch", "compass": "COMPASS", "rgb": "RGB-only COMPASS", "cpc": "CPC", "cmc": "CMC",
          "joint": "JOINT", "disjoint": "DISJOINT", "supervised": "Supervised (labels)", "constant": "Constant predictor"}
COMPARISONS = (("compass", "scratch"), ("rgb", "scratch"), ("compass", "rgb"),
               *((m, "scratch") for m in BASELINES), *(("compass", m) for m in BASELINES))


@dataclass(frozen=True)
class Protocol:
    """The seeds and schedule of the evidence experiments at one scale."""

    world: EvidenceWorld
    pretrain_seeds: tuple[int, ...] = (0, 1, 2)
    downstream_seeds: tuple[int, ...] = tuple(range(10))
    finetune_seeds: tuple[int, ...] = tuple(range(5))
    finetune_regimes: tuple[float, ...] = (0.2, 1.0)
    pre_steps: int = 480
    lrs: tuple[float, ...] = FT_LRS


PROTOCOLS = {
    "full": Protocol(EVIDENCE_WORLDS["full"]),
    "quick": Protocol(EVIDENCE_WORLDS["quick"], pretrain_seeds=(0, 1), downstream_seeds=(0, 1, 2), finetune_seeds=(0, 1),
                      pre_steps=3, lrs=(1e-3, 3e-3)),
    "gpu": Protocol(EVIDENCE_WORLDS["full"], pre_steps=20000),
}


def protocol_of(ws: Any) -> Protocol:
    return PROTOCOLS[getattr(ws, "scale_name", "full")]


@dataclass
class Rows:
    """Per-seed result rows of one experiment (written as its CSV)."""

    rows: list[dict[str, Any]] = field(default_factory=list)

    def add(self, **row: Any) -> None:
        self.rows.append(row)

    def grid(self, world_seed: int, method: str, regime: float, evaluation: str, pretrain_seeds: Sequence[int],
             downstream_seeds: Sequence[int], score: str = "test_l1") -> np.ndarray:
        """Scores (test, or ``val_l1``) as a (pretraining seed, downstream seed) grid."""
        index = {(r["pretrain_seed"], r["seed"]): r[score] for r in self.rows
                 if r["world_seed"] == world_seed and r["method"] == method and r["regime"] == regime
                 and r["evaluation"] == evaluation}
        return np.array([[index[(p, i)] for i in downstream_seeds] for p in pretrain_seeds], np.float64)


def _subset(n: int, fraction: float, seed: int) -> np.ndarray:
    """The training clips a downstream seed gives every method at a label regime."""
    if fraction >= 1.0:
        return np.arange(n)
    keep = max(1, round(fraction * n))
    return np.sort(np.random.default_rng(seed).permutation(n)[:keep])


class _World:
    """One world seed's data, checkpoints and clip tensors."""

    def __init__(self, ws: Any, protocol: Protocol, world_seed: int) -> None:
        from compass.data.clips import split_clips
        from compass.tasks import get_task

        self.ws, self.protocol, self.world_seed = ws, protocol, world_seed
        self.pretrain_spec, self.racing_spec = protocol.world.for_seed(world_seed)
        self.task = get_task("racing")
        self.racing = ws.racing(self.racing_spec)
        self.parts = split_clips(self.racing, self.task.annotations[protocol.world.split], self.task.target,
                                 self.task.clip_len)
        self._tensors: dict[str, tuple[torch.Tensor, np.ndarray]] = {}

    def checkpoint(self, method: str, seed: int) -> Path:
        return Path(self.ws.pretrained(method, "paper", steps=self.protocol.pre_steps, world=self.pretrain_spec,
                                       seed=seed))

    def tensors(self, part: str) -> tuple[torch.Tensor, np.ndarray]:
        """Every clip of `part` as one input tensor (no augmentation) and its targets, in order."""
        if part not in self._tensors:
            from compass.data.clips import ClipBatches

            clips = getattr(self.parts, part)
            batches = ClipBatches(self.racing, clips, self.ws.scale.ft_size, 64, outputs=self.task.outputs,
                                  to_model=self.task.to_model)
            xs: list[torch.Tensor] = [torch.empty(0)] * len(clips)
            try:
                for x, _, index in batches:
                    for k, i in enumerate(index.tolist()):
                        xs[i] = x[k]
            finally:
                batches.close()
            self._tensors[part] = (torch.stack(xs), np.asarray(batches.targets, np.float64))
        return self._tensors[part]

    def l1(self, pred: np.ndarray, target: np.ndarray) -> float:
        return float(self.task.metrics(np.asarray(pred, np.float32), np.asarray(target, np.float32))[self.task.primary])


def _features(world: _World, encoder: torch.nn.Module) -> dict[str, np.ndarray]:
    """The probe's features of every part, batch-norm statistics first re-estimated on the
    training images."""
    from compass.linear_probe import encode, recalibrate_batch_norm

    device = torch.device("cpu")

    def batches(x: torch.Tensor) -> list[torch.Tensor]:
        return [x[i:i + 64] for i in range(0, len(x), 64)]

    recalibrate_batch_norm(encoder, batches(world.tensors("train")[0]), device)
    return {part: encode(encoder, batches(world.tensors(part)[0]), device) for part in ("train", "val", "test")}


def _probe_rows(world: _World, rows: Rows, method: str, pretrain_seed: int, encoder: torch.nn.Module, git: str) -> None:
    from compass.linear_probe import fit_ridge

    feats = _features(world, encoder)
    (_, y_train), (_, y_val), (_, y_test) = (world.tensors(p) for p in ("train", "val", "test"))
    for regime in world.protocol.world.regimes:
        for seed in world.protocol.downstream_seeds:
            keep = _subset(len(y_train), regime, seed)
            probe = fit_ridge(feats["train"][keep], y_train[keep], feats["val"], y_val, world.l1)
            rows.add(world_seed=world.world_seed, world=world.protocol.world.digest(), evaluation="probe", method=method,
                     pretrain_seed=pretrain_seed, regime=regime, seed=seed, choice=f"ridge {probe.penalty:g}",
                     val_l1=round(probe.val_error, 6), test_l1=round(world.l1(probe.predict(feats["test"]), y_test), 6),
                     trained_by=git)


def _constant_rows(world: _World, rows: Rows, evaluation: str, regimes: Sequence[float],
                   seeds: Sequence[int]) -> None:
    (_, y_train), (_, y_val), (_, y_test) = (world.tensors(p) for p in ("train", "val", "test"))
    for regime in regimes:
        for seed in seeds:
            median = np.median(y_train[_subset(len(y_train), regime, seed)], axis=0)
            for p in world.protocol.pretrain_seeds:
                rows.add(world_seed=world.world_seed, world=world.protocol.world.digest(), evaluation=evaluation,
                         method="constant", pretrain_seed=p, regime=regime, seed=seed, choice="training median",
                         val_l1=round(world.l1(np.tile(median, (len(y_val), 1)), y_val), 6),
                         test_l1=round(world.l1(np.tile(median, (len(y_test), 1)), y_test), 6), trained_by="")


def _git_of(checkpoint: Path) -> str:
    from compass.checkpoint import read_sidecar

    return str((read_sidecar(checkpoint) or {}).get("git", "unknown (not recorded)"))


def evidence_probe(ws: Any) -> Any:
    """Linear probes on frozen features, every method and control, every seed and regime."""
    from compass.finetune.task import load_encoder

    protocol = protocol_of(ws)
    rows = Rows()
    report = _report("Evidence (a): linear probes on frozen features", protocol, ws)
    for world_seed in ws.world_seeds:
        world = _World(ws, protocol, world_seed)
        _constant_rows(world, rows, "probe", protocol.world.regimes, protocol.downstream_seeds)
        for method in METHODS:
            for p in protocol.pretrain_seeds:
                checkpoint = world.checkpoint(method, p)
                encoder, _ = load_encoder(str(checkpoint), "rgb", ws.scale.pre_width)
                _probe_rows(world, rows, method, p, encoder, _git_of(checkpoint))
            ws.log(f"evidence-probe: world {world_seed}: {method} probed")
        for p in protocol.pretrain_seeds:  # the positive control: an encoder trained with labels
            run = _finetune(ws, world, "scratch", p, 0, 1.0, ws.scale.ft_lr)
            encoder, _ = load_encoder(str(run["out"]), "rgb", ws.scale.pre_width)
            _probe_rows(world, rows, "supervised", p, encoder, _git_of(world.checkpoint("scratch", p)))
    _summarise(report, rows, protocol, ws.world_seeds, "probe", [*METHODS, "supervised", "constant"],
               protocol.world.regimes, protocol.downstream_seeds)
    report.rows = rows.rows
    return report


def _finetune(ws: Any, world: _World, method: str, pretrain_seed: int, seed: int, regime: float, lr: float) -> dict[str, Any]:
    """One fine-tuning run; a share of the labels trains for proportionally more epochs, so that
    every regime takes the same number of optimiser steps and is validated at the same steps."""
    every = max(1, round(1 / regime))  # validated at the same optimiser steps in every regime
    return dict(ws.finetune("evidence", "racing", world.checkpoint(method, pretrain_seed), split=world.protocol.world.split,
                            seed=seed, data_fraction=regime, lr=lr, racing=world.racing_spec,
                            epochs=every * ws.scale.ft_epochs, val_every=every))


def evidence_finetune(ws: Any) -> Any:
    """Full fine-tuning of every method's encoder: the learning rate chosen per method on
    validation, then every seed and regime at it."""
    protocol = protocol_of(ws)
    rows = Rows()
    report = _report("Evidence (b): fine-tuning, the learning rate chosen per method on validation", protocol, ws)
    chosen: list[list[str]] = []
    for world_seed in ws.world_seeds:
        world = _World(ws, protocol, world_seed)
        _constant_rows(world, rows, "finetune", protocol.finetune_regimes, protocol.finetune_seeds)
        for method in METHODS:
            by_lr = {lr: float(np.mean([_finetune(ws, world, method, p, 0, 1.0, lr)["best_val_l1"]
                                        for p in protocol.pretrain_seeds])) for lr in protocol.lrs}
            lr = min(by_lr, key=lambda k: by_lr[k])  # validation only: the selection reads no test score
            chosen.append([str(world_seed), LABELS[method], *(f"{by_lr[k]:.4f}" for k in protocol.lrs), f"{lr:g}"])
            git = ""
            for p in protocol.pretrain_seeds:
                git = _git_of(world.checkpoint(method, p))
                for regime in protocol.finetune_regimes:
                    for seed in protocol.finetune_seeds:
                        r = _finetune(ws, world, method, p, seed, regime, lr)
                        rows.add(world_seed=world_seed, world=protocol.world.digest(), evaluation="finetune",
                                 method=method, pretrain_seed=p, regime=regime, seed=seed,
                                 choice=f"lr {lr:g}, epoch {int(r['best_epoch'])}", val_l1=round(r["best_val_l1"], 6),
                                 test_l1=round(r["test_l1"], 6), trained_by=git)
            ws.log(f"evidence-finetune: world {world_seed}: {method} at lr {lr:g}")
    report.table(["world seed", "method", *(f"validation L1 at lr {k:g}" for k in protocol.lrs), "chosen"], chosen,
                 "The learning rate of each method, chosen on the validation track (mean best-epoch validation L1 over "
                 "the pretraining seeds, downstream seed 0, 100 % of the labels).")
    _summarise(report, rows, protocol, ws.world_seeds, "finetune", [*METHODS, "constant"], protocol.finetune_regimes,
               protocol.finetune_seeds)
    report.rows = rows.rows
    return report


def evidence_world(ws: Any) -> Any:
    """The world's difficulty, set with Scratch alone on training and validation data (no
    pretrained method, no test score): Scratch's training and validation L1 against the
    constant predictor's, per world seed and regime."""
    from compass.experiments.tables import Report

    protocol = protocol_of(ws)
    report = Report("Evidence world: its difficulty, from Scratch alone on training and validation data")
    report.sections.append(protocol.world.describe() + ".\n\nThe rule, stated before it was applied: Scratch's "
                           "validation L1 at 100 % of the labels lies between 20 % and 80 % of the constant predictor's "
                           "on every world seed (clearly above zero error, clearly below the constant).")
    table = []
    verdicts = []
    for world_seed in ws.world_seeds:
        world = _World(ws, protocol, world_seed)
        (_, y_train), (_, y_val), _ = (world.tensors(p) for p in ("train", "val", "test"))
        for regime in protocol.world.regimes:
            runs = [_finetune(ws, world, "scratch", p, 0, regime, ws.scale.ft_lr) for p in protocol.pretrain_seeds]
            train = float(np.mean([next(row["train_l1"] for row in r["rows"] if row["epoch"] == r["best_epoch"])
                                   for r in runs]))
            val = float(np.mean([r["best_val_l1"] for r in runs]))
            median = np.median(y_train[_subset(len(y_train), regime, 0)], axis=0)
            const = world.l1(np.tile(median, (len(y_val), 1)), y_val)
            table.append([str(world_seed), f"{100 * regime:g} %", f"{train:.4f}", f"{val:.4f}", f"{const:.4f}",
                          f"{val / const:.2f}"])
            if regime == 1.0:
                verdicts.append(0.2 <= val / const <= 0.8)
    report.table(["world seed", "labels", "Scratch training L1", "Scratch validation L1", "constant validation L1",
                  "Scratch / constant"], table,
                 f"Scratch fine-tuned at lr {ws.scale.ft_lr:g}, the epoch chosen on validation, downstream seed 0, "
                 f"mean over pretraining (initialisation) seeds {', '.join(map(str, protocol.pretrain_seeds))}.")
    report.sections.append("Verdict: " + ("the world is within the rule on every world seed."
                                          if verdicts and all(verdicts) else "the world is OUTSIDE the rule: change the "
                                          "spec (and its version) before any pretrained method is run."))
    return report


def _report(title: str, protocol: Protocol, ws: Any) -> Any:
    from compass.experiments.tables import Report

    report = Report(title)
    report.sections.append("\n".join([
        "## Protocol (fixed before the results)", "",
        f"- World: {protocol.world.describe()}; world seeds {', '.join(map(str, ws.world_seeds))}.",
        f"- Pretraining: {protocol.pre_steps} steps, seeds {', '.join(map(str, protocol.pretrain_seeds))} per method; "
        f"downstream seeds {protocol.downstream_seeds[0]}..{protocol.downstream_seeds[-1]} per pretraining seed for the "
        f"probe, {protocol.finetune_seeds[0]}..{protocol.finetune_seeds[-1]} for fine-tuning (the same data subset, head "
        "initialisation and batch order for every method); fine-tuning at "
        + ", ".join(f"{100 * f:g} %" for f in protocol.finetune_regimes) + " of the labels, every regime the same "
        "number of optimiser steps.",
        "- Score: test L1 on the held-out-appearance tracks, once per run; every choice (ridge penalty, learning rate, "
        "epoch) on the validation track.",
        f"- Decision rule: {DECISION_RULE}",
    ]))
    return report


def _summarise(report: Any, rows: Rows, protocol: Protocol, world_seeds: Sequence[int], evaluation: str,
               methods: Sequence[str], regimes: Sequence[float], d_seeds: Sequence[int]) -> None:
    """Per world seed: every method's mean test L1 with its interval, the paired differences
    with theirs and the rule's decision; then the findings that hold on every world seed."""
    p_seeds = protocol.pretrain_seeds
    decisions: dict[tuple[str, str, float], list[str]] = {}
    for w in world_seeds:
        table = []
        for regime in regimes:
            for m in methods:
                g = rows.grid(w, m, regime, evaluation, p_seeds, d_seeds)
                boot, t = hierarchical_bootstrap(g), seed_t_interval(g)
                table.append([f"{100 * regime:g} %", LABELS[m], f"{g.mean():.4f}",
                              f"[{min(boot.lo, t.lo):.4f}, {max(boot.hi, t.hi):.4f}]", f"{g.std(ddof=1):.4f}"])
        report.table(["labels", "method", "test L1 (mean)", "95 % interval", "sd over all runs"], table,
                     f"### World seed {w}: test L1 per method ({len(p_seeds)} x {len(d_seeds)} runs each)")
        diffs = []
        for regime in regimes:
            for a, b in COMPARISONS:
                d = paired_difference(rows.grid(w, a, regime, evaluation, p_seeds, d_seeds),
                                      rows.grid(w, b, regime, evaluation, p_seeds, d_seeds))
                verdict = decide(d)
                decisions.setdefault((a, b, regime), []).append(verdict)
                diffs.append([f"{100 * regime:g} %", f"{LABELS[a]} - {LABELS[b]}", f"{d.mean:+.4f}",
                              f"[{d.lo:+.4f}, {d.hi:+.4f}]", verdict])
        report.table(["labels", "paired difference", "mean", "95 % interval", "decision"], diffs,
                     f"### World seed {w}: paired differences (negative: the first has the lower error)")
    findings = []
    for (a, b, regime), verdicts in decisions.items():
        if len(set(verdicts)) == 1 and verdicts[0] != "no difference" and len(verdicts) == len(world_seeds):
            findings.append(f"- At {100 * regime:g} % of the labels, {LABELS[a]} is {verdicts[0]} than {LABELS[b]} "
                            f"on every world seed ({', '.join(map(str, world_seeds))}).")
    if len(world_seeds) < 2:
        findings = ["- One world seed only: no finding is stated (the rule asks for two)."]
    report.sections.append("## Findings (the rule, on every world seed)\n\n"
                           + ("\n".join(findings) if findings else "- None: no comparison is decided the same way on "
                              "every world seed."))
    _exploratory(report, rows, world_seeds, evaluation, methods, regimes, p_seeds, d_seeds)


def _exploratory(report: Any, rows: Rows, world_seeds: Sequence[int], evaluation: str, methods: Sequence[str],
                 regimes: Sequence[float], p_seeds: Sequence[int], d_seeds: Sequence[int]) -> None:
    """The same comparisons on the validation track (the training appearance), labelled as what
    they are: not the pre-registered test, and optimistic, since every choice was made there."""
    lines = []
    for w in world_seeds:
        for regime in regimes:
            means = {m: rows.grid(w, m, regime, evaluation, p_seeds, d_seeds, "val_l1").mean() for m in methods}
            d = paired_difference(rows.grid(w, "compass", regime, evaluation, p_seeds, d_seeds, "val_l1"),
                                  rows.grid(w, "scratch", regime, evaluation, p_seeds, d_seeds, "val_l1"))
            lines.append([str(w), f"{100 * regime:g} %", *(f"{means[m]:.4f}" for m in methods),
                          f"{d.mean:+.4f} [{d.lo:+.4f}, {d.hi:+.4f}]"])
    report.table(["world seed", "labels", *(f"{LABELS[m]} validation L1" for m in methods),
                  "COMPASS - Scratch (validation)"], lines,
                 "## Exploratory, not the test: the validation track\n\nThe validation track has the training "
                 "tracks' appearance, and every choice (penalty, learning rate, epoch) was made on it, so these figures "
                 "are optimistic and answer a different question: how well each representation serves the task in the "
                 "appearance it was fitted in. They were not part of the decision rule and decide nothing.")


EVIDENCE_EXPERIMENTS = {"evidence-world": evidence_world, "evidence-probe": evidence_probe,
                        "evidence-finetune": evidence_finetune}


def write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """The per-seed rows as CSV (atomic)."""
    from compass.utils.files import write_csv_atomic

    write_csv_atomic(path, rows, list(dict.fromkeys(k for r in rows for k in r)))

