"""Evidence that can answer the paper's question: does COMPASS pretraining help a downstream task,
and by how much? The protocol below, the endpoints and the gates were written, and committed,
before any method was run on the world they use (:mod:`compass.experiments.world`, version 2).

Protocol
--------
- Unit: a world seed. Each world seed draws its own pretraining world and racing set; every
  method is pretrained once on it (pretraining seed = world seed) and every comparison is paired
  within it. ``--world-seeds 0-11`` (12 units) is the protocol's; a unit's score is the mean over
  its downstream seeds.
- Methods: COMPASS and RGB-only COMPASS (pretrained, :attr:`Protocol.pre_steps` steps each, the
  same for both); the random encoder (Scratch's initialisation of the unit's seed; in the
  probe, batch-norm statistics from data); the positive control, an encoder trained with the
  labels (Scratch fine-tuned on 100 % of the training clips, the epoch chosen on validation
  (a)); the constant predictor (the training subset's median).
- Pretraining length: chosen before the experiments by ``evidence-pilot`` on a world seed that is
  no unit (:attr:`Protocol.pilot_seed`), from validation (a) alone: the smallest of
  :attr:`Protocol.pilot_steps` whose probe validation L1 at 20 % of the labels is within
  :data:`PLATEAU` of the best one's (the plateau). The learning rates of fine-tuning are chosen
  there too, per method, so that no unit's data takes part in any choice.
- Evaluation (a), ``evidence-probe``: a linear probe on frozen features (time- and space-pooled),
  batch-norm statistics re-estimated on the training images for every encoder; a ridge head whose
  penalty is chosen by leave-one-track-out over the training tracks from
  :data:`compass.linear_probe.WIDE_RIDGES` (the share of choices at the grid's edge is reported);
  predictions clipped to the labels' range [0, 1]. Downstream seed i draws the training clips for
  every method alike: a random subset at 5 % and 20 %, a bootstrap resample at 100 % (so that a
  seed varies the data at every regime).
- Evaluation (b), ``evidence-finetune``: full fine-tuning, the learning rate decayed tenfold after
  three quarters of the epochs, the rate chosen per method on the pilot world's validation (a),
  the epoch chosen per run on validation (a); each model is then scored on every test split.
  Every regime trains for the same number of optimiser steps (fewer labels do not also mean
  fewer updates). Downstream seeds 0..9 (the subset; at 100 % the same clips, other head
  initialisations and batch orders).
- Test splits, each of whole new tracks: (a) the labelled appearance (primary), (b) an
  appearance in pretraining and in no labelled track, (c) one in neither. Test L1, scored once
  per run; nothing that chooses reads a test score.
- Gates, checked first and printed at the top of every report: (1) on each test split, the
  positive control beats the constant predictor with a t interval over units entirely below 0
  (probe: at the primary endpoint's 20 %; fine-tuning: Scratch at 100 %); a split that fails is
  *uninformative*, and nothing on it is decided. (2) Difficulty: Scratch fine-tuned on 100 % of
  the labels reaches a validation (a) L1 between 0.2 and 0.8 of the constant's, as the mean over
  every run (every unit and downstream seed), not over one.
- Primary endpoint (one, declared here): :data:`PRIMARY`, COMPASS - random encoder, linear
  probe, test split (a), 20 % of the labels. Secondaries: :data:`PROBE_SECONDARIES` and
  :data:`FINETUNE_SECONDARIES`, each family under Holm's correction.
- Decision rule: :data:`compass.utils.stats.UNIT_RULE`; every report prints the minimum
  detectable effect at 80 % power from the measured spread of the units' differences.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from compass.checkpoint import read_sidecar, resolve_checkpoint, weights_path
from compass.data.clips import ClipBatches, annotated_clips
from compass.experiments.report import Report
from compass.experiments.world import EVIDENCE_WORLDS, SPLITS, EvidenceWorld, data_digest
from compass.linear_probe import encode, fit_ridge_grouped, recalibrate_batch_norm
from compass.tasks import get_task
from compass.utils.files import write_csv_atomic, write_json_atomic
from compass.utils.stats import UNIT_RULE, UnitTest, holm, unit_test
from compass.weights import load_encoder, load_finetuned

__all__ = ["EVIDENCE_EXPERIMENTS", "FINETUNE_SECONDARIES", "PRIMARY", "PROBE_SECONDARIES", "Endpoint", "Protocol",
           "gate_verdicts", "write_rows"]

FT_LRS = (3e-4, 1e-3, 3e-3)
PLATEAU = 0.003  # L1: a pilot step count within this of the best one's validation L1 is on the plateau
LABEL_RANGE = (0.0, 1.0)  # the racing set's normalised steering
PROBE_METHODS = ("random", "compass", "rgb", "supervised", "constant")
FINETUNE_METHODS = ("scratch", "compass", "rgb", "constant")
PRESET = {"random": "scratch", "scratch": "scratch", "compass": "compass", "rgb": "rgb"}
LABELS = {"random": "random encoder", "scratch": "Scratch", "compass": "COMPASS", "rgb": "RGB-only COMPASS",
          "supervised": "supervised encoder (labels)", "constant": "constant predictor"}
PARTS = ("val_a", "test_a", "val_b", "test_b", "test_c")  # what every row scores


@dataclass(frozen=True)
class Endpoint:
    """A paired comparison A - B on test split `split` at a share `regime` of the labels."""

    a: str
    b: str
    split: str
    regime: float

    def label(self) -> str:
        return f"{LABELS[self.a]} - {LABELS[self.b]}, split ({self.split}), {100 * self.regime:g} % labels"


PRIMARY = Endpoint("compass", "random", "a", 0.2)
PROBE_SECONDARIES = (Endpoint("compass", "random", "b", 0.2), Endpoint("compass", "rgb", "a", 0.2),
                     Endpoint("rgb", "random", "a", 0.2), Endpoint("compass", "random", "a", 0.05),
                     Endpoint("compass", "random", "a", 1.0), Endpoint("compass", "random", "c", 0.2))
FINETUNE_SECONDARIES = (Endpoint("compass", "scratch", "a", 0.05), Endpoint("compass", "scratch", "a", 0.2),
                        Endpoint("compass", "scratch", "a", 1.0), Endpoint("compass", "rgb", "a", 0.2),
                        Endpoint("compass", "scratch", "b", 0.2), Endpoint("compass", "scratch", "c", 0.2))


@dataclass(frozen=True)
class Protocol:
    """The units, seeds and schedule of the evidence experiments at one scale."""

    world: EvidenceWorld
    units: tuple[int, ...] = tuple(range(12))
    downstream_seeds: tuple[int, ...] = tuple(range(10))
    finetune_seeds: tuple[int, ...] = tuple(range(10))
    pre_steps: int = 960  # chosen by evidence-pilot (results/evidence-pilot.md)
    pilot_seed: int = 1000
    # Candidates up to what fits 12 units in the hour (COMPASS pretrains 480 steps of this world in
    # about 73 s on 2 cores, RGB-only in less; a unit also writes its world, about 40 s).
    pilot_steps: tuple[int, ...] = (240, 480, 960)
    lrs: tuple[float, ...] = FT_LRS


PROTOCOLS = {
    "full": Protocol(EVIDENCE_WORLDS["full"]),
    "quick": Protocol(EVIDENCE_WORLDS["quick"], units=(0, 1, 2), downstream_seeds=(0, 1, 2), finetune_seeds=(0, 1),
                      pre_steps=3, pilot_steps=(2, 4), lrs=(1e-3, 3e-3)),
    "gpu": Protocol(EVIDENCE_WORLDS["full"], pre_steps=20000, pilot_steps=(5000, 10000, 20000)),
}


def protocol_of(ws: Any) -> Protocol:
    return PROTOCOLS[getattr(ws, "scale_name", "full")]


def units_of(ws: Any) -> tuple[int, ...]:
    """The units this call runs: the world seeds asked for, else the protocol's."""
    return tuple(getattr(ws, "world_seeds", ()) or protocol_of(ws).units)


def draw(n: int, regime: float, unit: int, seed: int) -> np.ndarray:
    """The training clips downstream seed `seed` of `unit` gives every method: a random subset
    at a share below 1, a bootstrap resample (with replacement) at 1."""
    rng = np.random.default_rng([unit, seed])
    if regime >= 1.0:
        return np.sort(rng.integers(n, size=n))
    return np.sort(rng.permutation(n)[:max(2, round(regime * n))])


@dataclass
class Rows:
    """Result rows of one experiment (its CSV): one per unit, method, regime and downstream seed."""

    rows: list[dict[str, Any]] = field(default_factory=list)

    def add(self, **row: Any) -> None:
        self.rows.append(row)

    def unit_means(self, method: str, regime: float, score: str, units: Sequence[int]) -> np.ndarray:
        """Each unit's mean `score` (a column such as ``test_a``) over its downstream seeds."""
        out = []
        for u in units:
            values = [r[score] for r in self.rows if r["world_seed"] == u and r["method"] == method
                      and r["regime"] == regime]
            if not values:
                raise ValueError(f"no {method} rows at {regime:g} for world seed {u}")
            out.append(float(np.mean(values)))
        return np.asarray(out)


class _Unit:
    """One world seed's data, checkpoints and clip tensors."""

    def __init__(self, ws: Any, protocol: Protocol, world_seed: int) -> None:

        self.ws, self.protocol, self.world_seed = ws, protocol, world_seed
        self.pretrain_spec, self.racing_spec = protocol.world.for_seed(world_seed)
        self.task = get_task("racing")
        self.racing = ws.racing(self.racing_spec)
        self.data = f"{data_digest(ws.world(self.pretrain_spec))}+{data_digest(self.racing)}"
        self._tensors: dict[str, tuple[torch.Tensor, np.ndarray, np.ndarray]] = {}

    def checkpoint(self, method: str, steps: int | None = None, save_every: int = 0) -> Path:
        return Path(self.ws.pretrained(PRESET[method], "paper", steps=steps or self.protocol.pre_steps,
                                       world=self.pretrain_spec, seed=self.world_seed, save_every=save_every))

    def tensors(self, part: str) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
        """Every clip of `part` as one input tensor (no augmentation), its targets and its track."""
        if part not in self._tensors:

            clips = annotated_clips(self.racing, f"racing_{part}_ann.json", self.task.target, self.task.clip_len)
            batches = ClipBatches(self.racing, clips, self.ws.scale.ft_size, 64, outputs=self.task.outputs,
                                  to_model=self.task.to_model)
            xs: list[torch.Tensor] = [torch.empty(0)] * len(clips)
            try:
                for x, _, index in batches:
                    for k, i in enumerate(index.tolist()):
                        xs[i] = x[k]
            finally:
                batches.close()
            tracks = np.asarray([c[0].video for c in clips])
            self._tensors[part] = (torch.stack(xs), np.asarray(batches.targets, np.float64), tracks)
        return self._tensors[part]

    def l1(self, pred: np.ndarray, target: np.ndarray) -> float:
        return float(np.abs(np.asarray(pred, np.float64)[:, 0] - np.asarray(target, np.float64)[:, 0]).mean())

    def constant_l1(self, part: str, keep: np.ndarray | None = None) -> float:
        y_train = self.tensors("train")[1]
        median = np.median(y_train if keep is None else y_train[keep], axis=0)
        y = self.tensors(part)[1]
        return self.l1(np.tile(median, (len(y), 1)), y)


def _features(unit: _Unit, encoder: torch.nn.Module) -> dict[str, np.ndarray]:
    """Pooled features of every part, batch-norm statistics first re-estimated on the training
    images."""

    device = torch.device("cpu")

    def batches(x: torch.Tensor) -> list[torch.Tensor]:
        return [x[i:i + 64] for i in range(0, len(x), 64)]

    recalibrate_batch_norm(encoder, batches(unit.tensors("train")[0]), device)
    return {part: encode(encoder, batches(unit.tensors(part)[0]), device) for part in ("train", *PARTS)}


def _provenance(unit: _Unit, trained_by: str) -> dict[str, Any]:
    return dict(world=unit.protocol.world.digest(), data=unit.data, trained_by=trained_by,
                allow_dirty=bool(getattr(unit.ws, "allow_dirty", False)))


def _probe_rows(unit: _Unit, rows: Rows, method: str, encoder: torch.nn.Module, git: str,
                seeds: Sequence[int], regimes: Sequence[float]) -> None:

    feats = _features(unit, encoder)
    _, y_train, tracks = unit.tensors("train")
    for regime in regimes:
        for seed in seeds:
            keep = draw(len(y_train), regime, unit.world_seed, seed)
            probe = fit_ridge_grouped(feats["train"][keep], y_train[keep], tracks[keep], unit.l1, LABEL_RANGE)
            scores = {p: round(unit.l1(probe.predict(feats[p]), unit.tensors(p)[1]), 6) for p in PARTS}
            rows.add(world_seed=unit.world_seed, evaluation="probe", method=method, regime=regime, seed=seed,
                     choice=f"ridge {probe.penalty:g}", at_edge=int(probe.at_edge), **scores,
                     **_provenance(unit, git))


def _constant_rows(unit: _Unit, rows: Rows, evaluation: str, seeds: Sequence[int], regimes: Sequence[float],
                   every_clip: bool = False) -> None:
    """The constant predictor: the median of the seed's training draw, or with `every_clip` of
    every training clip (fine-tuning draws its subsets itself)."""
    y_train = unit.tensors("train")[1]
    for regime in regimes:
        for seed in seeds:
            keep = None if every_clip else draw(len(y_train), regime, unit.world_seed, seed)
            scores = {p: round(unit.constant_l1(p, keep), 6) for p in PARTS}
            rows.add(world_seed=unit.world_seed, evaluation=evaluation, method="constant", regime=regime, seed=seed,
                     choice="training median", at_edge=0, **scores, **_provenance(unit, ""))


def _git_of(checkpoint: Path) -> str:

    return str((read_sidecar(checkpoint) or {}).get("git", "unknown (not recorded)"))


def _finetune(unit: _Unit, method: str, seed: int, regime: float, lr: float) -> dict[str, Any]:
    """One fine-tuning run on split (a); a share of the labels trains for proportionally more
    epochs, so that every regime takes the same number of optimiser steps and is validated at
    the same steps; the rate drops tenfold after three quarters of them."""
    ws = unit.ws
    every = max(1, round(1 / regime))
    epochs = every * ws.scale.ft_epochs
    return dict(ws.finetune("evidence", "racing", unit.checkpoint(method), split="unseen", seed=seed,
                            data_fraction=regime, lr=lr, racing=unit.racing_spec, epochs=epochs, val_every=every,
                            lr_milestones=(max(1, (3 * epochs) // 4),)))


def _supervised(unit: _Unit) -> tuple[dict[str, Any], torch.nn.Module]:
    """The positive control: Scratch fine-tuned on every training clip (downstream seed 0), and
    its encoder."""

    run = _finetune(unit, "scratch", 0, 1.0, unit.ws.scale.ft_lr)
    encoder, _ = load_encoder(str(run["out"]), "rgb", unit.ws.scale.pre_width)
    return run, encoder


def evidence_probe(ws: Any) -> Any:
    """Linear probes on frozen features: every method and control, unit, regime and seed."""

    protocol = protocol_of(ws)
    protocol.world.check()
    units = units_of(ws)
    rows, difficulty = Rows(), []
    for u in units:
        unit = _Unit(ws, protocol, u)
        _constant_rows(unit, rows, "probe", protocol.downstream_seeds, protocol.world.regimes)
        for method in ("random", "compass", "rgb"):
            checkpoint = unit.checkpoint(method)
            encoder, _ = load_encoder(str(checkpoint), "rgb", ws.scale.pre_width)
            _probe_rows(unit, rows, method, encoder, _git_of(checkpoint), protocol.downstream_seeds,
                        protocol.world.regimes)
        run, encoder = _supervised(unit)
        _probe_rows(unit, rows, "supervised", encoder, _git_of(resolve_checkpoint(run["out"])),
                    protocol.downstream_seeds, protocol.world.regimes)
        difficulty.append(run["best_val_l1"] / unit.constant_l1("val_a"))
        ws.log(f"evidence-probe: world seed {u} probed ({len(rows.rows)} rows so far)")
    report = _report("Evidence (a): linear probes on frozen features", protocol, units)
    gates = gate_verdicts(rows, "supervised", PRIMARY.regime, units, difficulty)
    _write_gates(report, gates, "the positive control is the supervised encoder, probed at "
                 f"{100 * PRIMARY.regime:g} % of the labels")
    _write_endpoints(report, rows, units, gates, [PRIMARY], "Primary endpoint", primary=True)
    _write_endpoints(report, rows, units, gates, [e for e in PROBE_SECONDARIES if e.regime in protocol.world.regimes],
                     "Secondary endpoints (Holm's correction over this family)")
    _write_means(report, rows, units, PROBE_METHODS, protocol.world.regimes)
    shares = [[LABELS[m], f"{100 * np.mean([r['at_edge'] for r in rows.rows if r['method'] == m]):.1f} %"]
              for m in ("random", "compass", "rgb", "supervised")]
    report.table(["encoder", "penalty at the grid's edge"], shares,
                 "## The probe\n\nShare of the ridge fits whose leave-one-track-out penalty is the grid's first or "
                 "last value (the grid is meant to hold the choice inside it in at least 90 % of fits).")
    _write_exploratory(report, rows, units, protocol.world.regimes)
    report.rows = rows.rows
    return report


def evidence_finetune(ws: Any) -> Any:
    """Full fine-tuning of Scratch, COMPASS and RGB-only: the rate chosen per method on the pilot
    world, then every unit, regime and seed at it, each model scored on every split."""
    protocol = protocol_of(ws)
    protocol.world.check()
    units = units_of(ws)
    rows = Rows()
    lrs, chosen = _pilot_rates(ws, protocol)
    difficulty = []
    for u in units:
        unit = _Unit(ws, protocol, u)
        _constant_rows(unit, rows, "finetune", protocol.finetune_seeds, protocol.world.regimes, every_clip=True)
        for method in ("scratch", "compass", "rgb"):
            git = _git_of(unit.checkpoint(method))
            for regime in protocol.world.regimes:
                for seed in protocol.finetune_seeds:
                    run = _finetune(unit, method, seed, regime, lrs[method])
                    scores = _scores_of(unit, Path(run["out"]))
                    rows.add(world_seed=u, evaluation="finetune", method=method, regime=regime, seed=seed,
                             choice=f"lr {lrs[method]:g}, epoch {int(run['best_epoch'])}", at_edge=0, **scores,
                             **_provenance(unit, git))
                    if method == "scratch" and regime == 1.0:
                        difficulty.append(run["best_val_l1"] / unit.constant_l1("val_a"))
            ws.log(f"evidence-finetune: world seed {u}: {method} at lr {lrs[method]:g}")
    report = _report("Evidence (b): fine-tuning, the learning rate chosen per method on the pilot world", protocol, units)
    gates = gate_verdicts(rows, "scratch", 1.0, units, difficulty)
    _write_gates(report, gates, "the positive control is Scratch fine-tuned on 100 % of the labels")
    report.table(["method", *(f"pilot validation (a) L1 at lr {k:g}" for k in protocol.lrs), "chosen"], chosen,
                 f"The learning rate of each method, chosen on the pilot world's (seed {protocol.pilot_seed}, no unit) "
                 "validation (a) track: best-epoch validation L1, downstream seed 0, 100 % of the labels.")
    _write_endpoints(report, rows, units, gates,
                     [e for e in FINETUNE_SECONDARIES if e.regime in protocol.world.regimes],
                     "Secondary endpoints (Holm's correction over this family)")
    _write_means(report, rows, units, FINETUNE_METHODS, protocol.world.regimes)
    _write_exploratory(report, rows, units, protocol.world.regimes, baseline="scratch")
    report.rows = rows.rows
    return report


def _scores_of(unit: _Unit, run: Path) -> dict[str, float]:
    """A fine-tuned model (its validation-chosen checkpoint) scored on every part, clipped to the
    labels' range as the probe's predictions are."""

    kept = run / "split_scores.json"  # a later call (another part of the units) reads them, not the model again
    if kept.is_file():
        return {k: float(v) for k, v in json.loads(kept.read_text()).items()}
    model, _, _, _ = load_finetuned(run)
    out = {}
    with torch.no_grad():
        for part in PARTS:
            x, y, _ = unit.tensors(part)
            pred = torch.cat([model(x[i:i + 64]) for i in range(0, len(x), 64)]).float().numpy()
            out[part] = round(unit.l1(np.clip(pred, *LABEL_RANGE), y), 6)
    write_json_atomic(kept, out)
    return out


def _pilot_rates(ws: Any, protocol: Protocol) -> tuple[dict[str, float], list[list[str]]]:
    """The learning rate of each method, chosen on the pilot world's validation (a) alone."""
    pilot = _Unit(ws, protocol, protocol.pilot_seed)
    lrs, table = {}, []
    for method in ("scratch", "compass", "rgb"):
        by_lr = {lr: float(_finetune(pilot, method, 0, 1.0, lr)["best_val_l1"]) for lr in protocol.lrs}
        lrs[method] = min(by_lr, key=lambda k: by_lr[k])
        table.append([LABELS[method], *(f"{by_lr[k]:.4f}" for k in protocol.lrs), f"{lrs[method]:g}"])
    return lrs, table


def evidence_pilot(ws: Any) -> Any:
    """The pretraining length, from the pilot world's validation (a) alone: COMPASS pretrained to
    the longest candidate, a checkpoint kept at each, probed at 20 % of the labels."""

    protocol = protocol_of(ws)
    protocol.world.check()
    unit = _Unit(ws, protocol, protocol.pilot_seed)
    longest = max(protocol.pilot_steps)
    every = int(np.gcd.reduce(np.asarray(protocol.pilot_steps)))
    final = unit.checkpoint("compass", steps=longest, save_every=every)
    rows = Rows()
    table, val = [], {}
    for steps in (0, *protocol.pilot_steps):
        checkpoint = unit.checkpoint("random") if steps == 0 else weights_path(final.parent, steps)
        encoder, _ = load_encoder(str(checkpoint), "rgb", ws.scale.pre_width)
        method = f"compass@{steps}" if steps else "random"
        _probe_rows(unit, rows, method, encoder, _git_of(checkpoint), protocol.downstream_seeds, (PRIMARY.regime,))
        val[steps] = float(np.mean([r["val_a"] for r in rows.rows if r["method"] == method]))
        table.append([str(steps) if steps else "0 (random encoder)", f"{val[steps]:.4f}"])
    best = min(val[s] for s in protocol.pilot_steps)
    chosen = min(s for s in protocol.pilot_steps if val[s] <= best + PLATEAU)

    report = Report("Evidence pilot: the pretraining length, from validation alone")
    report.sections.append(
        f"{protocol.world.describe(protocol.pilot_seed)}.\n\nThe rule, stated before the pilot ran: the pretraining "
        f"length is the smallest of {', '.join(map(str, protocol.pilot_steps))} steps whose COMPASS probe validation (a) "
        f"L1 at {100 * PRIMARY.regime:g} % of the labels (mean over downstream seeds "
        f"{protocol.downstream_seeds[0]}..{protocol.downstream_seeds[-1]}) is within {PLATEAU} of the best candidate's. "
        f"The pilot world (seed {protocol.pilot_seed}) is no unit of the experiments; no test score is read.\n\n"
        "Controls: the pilot scores no test split, so it has no positive-control gate (evidence-probe checks one "
        "on each test split, over every unit); its reference is the random encoder (0 steps) on the same "
        "validation tracks.")
    report.table(["pretraining steps", "probe validation (a) L1"], table, "")
    report.sections.append(f"Chosen: **{chosen} steps** (the protocol's `pre_steps` is {protocol.pre_steps}"
                           + ("" if chosen == protocol.pre_steps else "; set it to the chosen value and rerun") + ").")
    report.rows = rows.rows
    return report


def gate_verdicts(rows: Rows, control: str, regime: float, units: Sequence[int],
                  difficulty: Sequence[float]) -> dict[str, Any]:
    """The gates: per test split, whether `control` beats the constant predictor at `regime`
    with a t interval over units entirely below 0 (split -> (passed, its UnitTest)); and the
    difficulty ratio's mean over every run, inside [0.2, 0.8] or not."""
    out: dict[str, Any] = {}
    for split, (test, _, _) in SPLITS.items():
        t = unit_test(rows.unit_means(control, regime, test, units) - rows.unit_means("constant", regime, test, units))
        out[split] = (t.hi < 0, t)
    ratio = float(np.mean(difficulty)) if difficulty else float("nan")
    out["difficulty"] = (0.2 <= ratio <= 0.8, ratio, (min(difficulty), max(difficulty)) if difficulty else (0, 0))
    return out


def _write_gates(report: Any, gates: dict[str, Any], control: str) -> None:
    """The gates' verdicts, as the report's first section."""
    lines = ["## Gates (checked first)", ""]
    for split, (_, _, what) in SPLITS.items():
        passed, t = gates[split]
        lines.append(f"- Split ({split}), {what}: positive control - constant {t.mean:+.4f} [{t.lo:+.4f}, {t.hi:+.4f}]: "
                     + ("**passed**" if passed else "**failed: this split is uninformative**"))
    passed, ratio, (lo, hi) = gates["difficulty"]
    lines.append(f"- Difficulty: Scratch's validation (a) L1 at 100 % of the labels is {ratio:.2f} of the constant's "
                 f"(mean over every run; {lo:.2f}-{hi:.2f}): " + ("**passed** (0.2-0.8)" if passed else
                                                                   "**failed** (outside 0.2-0.8): nothing is decided"))
    lines += ["", f"({control}.)"]
    first = 1 if report.sections and report.sections[0].startswith("**PARTIAL") else 0  # the partial warning stays first
    report.sections.insert(first, "\n".join(lines))


def _informative(gates: dict[str, Any], split: str) -> bool:
    return bool(gates[split][0] and gates["difficulty"][0])


def _verdict(t: UnitTest, p: float, informative: bool) -> str:
    if not informative:
        return "uninformative (a gate failed)"
    if p < 0.05 and t.mean < 0:
        return "better"
    if p < 0.05 and t.mean > 0:
        return "worse"
    return f"no difference detected: |diff| < {t.bound():.4f}"


def _write_endpoints(report: Any, rows: Rows, units: Sequence[int], gates: dict[str, Any], endpoints: Sequence[Endpoint],
                     title: str, primary: bool = False) -> None:
    tests = [unit_test(rows.unit_means(e.a, e.regime, SPLITS[e.split][0], units)
                       - rows.unit_means(e.b, e.regime, SPLITS[e.split][0], units)) for e in endpoints]
    adjusted = [t.p for t in tests] if primary else holm([t.p for t in tests])
    table = [[e.label(), f"{t.mean:+.4f}", f"[{t.lo:+.4f}, {t.hi:+.4f}]", f"{t.p:.3g}",
              *([] if primary else [f"{p:.3g}"]), f"{t.sd:.4f}", f"{t.mde:.4f}", _verdict(t, p, _informative(gates, e.split))]
             for e, t, p in zip(endpoints, tests, adjusted)]
    report.table(["comparison", "mean difference", "95 % t interval", "p", *([] if primary else ["p (Holm)"]),
                  "sd over units", "MDE (80 % power)", "decision"], table,
                 f"## {title}\n\n{len(units)} units (world seeds {', '.join(map(str, units))}); negative: the first has "
                 "the lower error. MDE: the smallest true difference this many units of this spread detect with 80 % "
                 "probability.")


def _write_means(report: Any, rows: Rows, units: Sequence[int], methods: Sequence[str], regimes: Sequence[float]) -> None:
    table = []
    for regime in regimes:
        for m in methods:
            cells = []
            for split in SPLITS:
                t = unit_test(rows.unit_means(m, regime, SPLITS[split][0], units))
                cells.append(f"{t.mean:.4f} [{t.lo:.4f}, {t.hi:.4f}]")
            table.append([f"{100 * regime:g} %", LABELS[m], *cells])
    report.table(["labels", "method", "test (a) L1", "test (b) L1", "test (c) L1"], table,
                 "## Test L1 per method (mean over units, t interval)")


def _write_exploratory(report: Any, rows: Rows, units: Sequence[int], regimes: Sequence[float],
                       baseline: str = "random") -> None:
    table = []
    for regime in regimes:
        for part in ("val_a", "val_b"):
            t = unit_test(rows.unit_means("compass", regime, part, units) - rows.unit_means(baseline, regime, part, units))
            table.append([f"{100 * regime:g} %", part, f"{t.mean:+.4f} [{t.lo:+.4f}, {t.hi:+.4f}]"])
    report.table(["labels", "validation part", f"COMPASS - {LABELS[baseline]}"], table,
                 "## Exploratory, not the test: the validation tracks\n\nChoices were made on validation (a) (the epoch in "
                 "fine-tuning), so these figures are optimistic; they decide nothing.")


def _report(title: str, protocol: Protocol, units: Sequence[int]) -> Any:

    report = Report(title)
    if tuple(units) != protocol.units:  # a part of the run: its decisions are an interim look
        report.sections.append(f"**PARTIAL: {len(units)} of the protocol's {len(protocol.units)} units "
                               f"({', '.join(map(str, units))}). The intervals and decisions below are an interim look at "
                               "them, not the experiment's result, which is the call with every unit.**")
    report.sections.append("\n".join([
        "## Protocol (fixed before the results)", "",
        f"- World: {protocol.world.describe()}.",
        f"- Units: world seeds {', '.join(map(str, units))}; pretraining {protocol.pre_steps} steps (chosen by "
        f"evidence-pilot on world seed {protocol.pilot_seed}), pretraining seed = world seed; downstream seeds "
        f"{protocol.downstream_seeds[0]}..{protocol.downstream_seeds[-1]} (probe), {protocol.finetune_seeds[0]}.."
        f"{protocol.finetune_seeds[-1]} (fine-tuning).",
        f"- Primary endpoint: {PRIMARY.label()}, linear probe.",
        "- Score: test L1 per split, once per run; every choice on training or validation data.",
        f"- Decision rule: {UNIT_RULE}",
    ]))
    return report


EVIDENCE_EXPERIMENTS = {"evidence-pilot": evidence_pilot, "evidence-probe": evidence_probe,
                        "evidence-finetune": evidence_finetune}


def write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """The rows as CSV (atomic)."""

    write_csv_atomic(path, rows, list(dict.fromkeys(k for r in rows for k in r)))
