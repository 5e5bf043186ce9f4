"""``python -m compass.finetune TASK``: fine-tune a pretrained encoder for vehicle steering
(``racing``), drone velocity (``drone``) or visual odometry (``vo``); score (``evaluate``) or run
(``predict``) a fine-tuned model; ``export`` an encoder to ONNX."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import signal
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from compass import export as export_command
from compass.checkpoint import CheckpointError
from compass.data.clips import image_size as first_image_size
from compass.errors import LoaderError
from compass.finetune.task import RegressionConfig, annotated_clips, evaluate, predict, run
from compass.finetune.vo import VOConfig, run_vo
from compass.tasks import RegressionTask, TrainingSettings, get_task
from compass.training import Stopped
from compass.utils.cli import (Parser, Renamed, checkpoint_flag, fail, fraction, given_flags, image_size, nonneg_int,
                               positive_float, positive_int, take_checkpoint)
from compass.utils.files import output_file, write_json_atomic, write_text_atomic
from compass.utils.stats import mean_std

ERRORS = (LoaderError, CheckpointError, ValueError, OSError)


def _wxh(size: tuple[int, int] | None, short_side: int) -> str:
    return f"{size[1]}x{size[0]}" if size is not None else f"short side {short_side}, aspect kept"


def _milestones(text: str) -> tuple[int, ...]:
    if text.strip().lower() in ("", "none"):
        return ()
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be epochs separated by commas (e.g. 8 or 8,12), got {text!r}") from None
    if any(v < 1 for v in values) or list(values) != sorted(set(values)):
        raise argparse.ArgumentTypeError(f"must be increasing epochs >= 1, got {text!r}")
    return values


def _scale(text: str) -> tuple[float, float]:
    try:
        low = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < low <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text!r}")
    return low, 1.0


def _runtime(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"],
                   help="auto (default) picks CUDA when available")
    p.add_argument("--threads", type=nonneg_int, default=0, help="loader threads decoding frames (default 0: every core)")


def _no_amp(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-amp", action="store_true",
                   help="no bfloat16 autocast (the default uses it on CUDA and on CPUs with AMX or AVX-512 BF16)")


def _resume(p: argparse.ArgumentParser, unit: str) -> None:
    p.add_argument("--resume", default="auto",
                   help=f"auto (default: continue the run in OUT when it was trained with the same settings; otherwise stop "
                   f"and name what differs), none (start afresh there; removes the old run's checkpoints), or {unit} "
                   "number")
    p.add_argument("--no-resume", dest="resume", action=Renamed, new="--resume", const="none")


def _resume_mode(args: argparse.Namespace) -> str:
    return str(args.resume)


def _regression(sub: Any, task: RegressionTask, summary: str, description: str) -> argparse.ArgumentParser:
    d, paper = task.defaults, task.paper
    p: argparse.ArgumentParser = sub.add_parser(task.name, help=summary, description=description)
    p.add_argument("--data", type=Path, default=None,
                   help=f"the set's folder (python -m compass.synth {task.name} writes one); required unless --config gives it")
    p.add_argument("--config", type=Path, default=None,
                   help="a run's config.json to repeat it: its settings are the base, the flags given override them")
    p.add_argument("--out", type=Path, required=True, help="where config.json, metrics.csv, best.json, checkpoints/ and curves.png go")
    p.add_argument("--checkpoint", default=None,
                   help="starting weights: a pretraining checkpoint (OUT/checkpoints/step_S.safetensors), a fine-tuned "
                   "model or its run folder, or the reference .pth.tar (default: from scratch)")
    p.add_argument("--freeze", action="store_true", help="freeze the encoder and train the head only (default: fine-tune all)")
    p.add_argument("--paper", dest="scale", action=Renamed, new="--scale", const="paper")
    p.add_argument("--scale", default="cpu", choices=["cpu", "paper"],
                   help=f"cpu (the default, CPU-sized: {_wxh(d.size, d.short_side)}, width {d.width}, {d.epochs} epochs) or paper, the "
                   f"reference code's settings: {_wxh(paper.size, paper.short_side)}, width {paper.width}, batch "
                   f"{paper.batch_size}, {paper.epochs} epochs, lr {paper.lr:g} / 10 after epoch "
                   f"{','.join(map(str, paper.lr_milestones))}, loss {paper.loss}"
                   + (f", random-resized crops of {paper.crop_scale[0]:g}-1 of the area" if paper.crop_scale[0] < 1 else "")
                   + "; the flags below override single settings")
    p.add_argument("--size", type=image_size, default=None,
                   help=f"input WIDTHxHEIGHT (default {_wxh(d.size, d.short_side)}; --scale paper: {_wxh(paper.size, paper.short_side)})")
    p.add_argument("--width", type=positive_float, default=None,
                   help=f"encoder width from scratch, a checkpoint brings its own (default {d.width}; --scale paper: {paper.width})")
    p.add_argument("--epochs", type=positive_int, default=None, help=f"epochs (default {d.epochs}; --scale paper: {paper.epochs})")
    p.add_argument("--batch-size", type=positive_int, default=None,
                   help=f"clips per batch (default {d.batch_size}; --scale paper: {paper.batch_size})")
    p.add_argument("--lr", type=positive_float, default=None, help=f"Adam learning rate (default {d.lr:g}; --scale paper: {paper.lr:g})")
    p.add_argument("--lr-milestones", type=_milestones, default=None,
                   help="epochs after which the learning rate drops by 10, comma-separated, or none (default none; "
                   f"--paper: {','.join(map(str, paper.lr_milestones))})")
    p.add_argument("--loss", default=None, choices=["l1", "mse"],
                   help=f"training loss (default {d.loss}; --scale paper: {paper.loss})")
    p.add_argument("--crop-scale", type=_scale, default=None,
                   help="random-resized crops for training covering this share of the area up to all of it, one crop "
                   f"per clip (default {d.crop_scale[0]:g}: none; --scale paper: {paper.crop_scale[0]:g})")
    p.add_argument("--repeats", type=positive_int, default=1,
                   help="independent runs with seeds SEED, SEED+1, ... in OUT/run0, run1, ...; summary.json has their "
                   "mean, std and each run (the paper's tables: 5)")
    p.add_argument("--runs", dest="repeats", action=Renamed, new="--repeats")
    p.add_argument("--data-fraction", type=fraction, default=1.0,
                   help="share of the training clips used, a seeded random subset (data-efficiency sweeps; default 1)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of initialisation, shuffling and crops (default 0)")
    p.add_argument("--keep-last", type=nonneg_int, default=3,
                   help="checkpoints kept besides the best epoch's (default 3; 0 keeps all)")
    _no_amp(p)
    _resume(p, "an epoch")
    p.add_argument("--quiet", action="store_true", help="the start, each epoch's line and the result: no progress bars")
    _runtime(p)
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m compass.finetune", description=__doc__)
    sub = parser.add_subparsers(dest="task", required=True, metavar="TASK")
    r = _regression(sub, get_task("racing"), "steering in [0, 1] from 2-frame RGB clips (L1)",
                    "Vehicle steering: RGB encoder + MLP, the last frame's steering of 2-frame clips; L1 against the "
                    "constant predictor, best and last epoch.")
    r.add_argument("--split", default="unseen", choices=["seen", "unseen"],
                   help="seen: test on the training tracks; unseen: on tracks never trained on (default)")
    _regression(sub, get_task("drone"), "velocity (vx, vy, vz, vyaw) from 3-frame RGB clips, per-axis errors",
                "Drone navigation: RGB encoder + MLP, velocities normalised with the reference ranges; errors per "
                "axis in m/s and rad/s against the constant predictor.")
    for name, verb in (("evaluate", "scores"), ("predict", "runs")):
        e = sub.add_parser(name, help=f"{verb} a fine-tuned racing or drone model on a set",
                           description=f"{verb.capitalize()} a fine-tuned model (a checkpoint, or a run folder: its best "
                           "epoch) on the clips of an annotation file.")
        checkpoint_flag(e, "a fine-tuned checkpoint (.safetensors with its sidecar) or its run folder (its best epoch)")
        e.add_argument("--data", type=Path, default=None,
                       help="the set's folder (the annotations' image paths are relative to it)")
        e.add_argument("old_data", nargs="?", type=Path, default=None, help=argparse.SUPPRESS)
        e.add_argument("--ann", default=None,
                       help="annotation file in DATA (default: the test file of the split the model was trained on)"
                       + ("; frames need no target" if name == "predict" else ""))
        e.add_argument("--split", default=None, help="take the test file of this split instead (racing: seen, unseen)")
        e.add_argument("--batch-size", type=positive_int, default=16, help="clips per batch (default 16)")
        e.add_argument("--out", type=Path, default=None,
                       help=("a file (NAME.json) or a folder: OUT/evaluation.json" if name == "evaluate" else
                             "a file (NAME.csv, or NAME.json for JSON) or a folder: OUT/predictions.csv (or .json with "
                             "--format json)")
                       + " (default: " + ("a line only" if name == "evaluate" else "CSV on stdout") + ")")
        if name == "predict":
            e.add_argument("--format", default="csv", choices=["csv", "json"], help="predictions.csv or .json (default csv)")
        e.add_argument("--quiet", action="store_true", help="no progress line (" + name + " prints its result only)")
        _runtime(e)
    v = sub.add_parser("vo", help="visual odometry on flow: flow encoder + pose head, KITTI metric on test sequences",
                       description="Visual odometry: trains on flow of KITTI-layout sequences (python -m compass.synth kitti "
                       "writes them; image-only sequences get DIS flow), chains the predicted motions of the test sequences "
                       "and scores them with the KITTI metric (per-frame scale, devkit and reference protocols).")
    v.add_argument("--data", type=Path, default=None,
                   help="a KITTI-layout root (sequences/XX, poses/XX.txt) or TartanAir-layout data with poses (flow from its "
                   "flow files or derived from depth and poses); required unless --config gives it")
    v.add_argument("--config", type=Path, default=None,
                   help="a run's config.json to repeat it: its settings are the base, the flags given override them")
    v.add_argument("--out", type=Path, required=True, help="where config.json, metrics.csv, checkpoints/ and results.json go")
    v.add_argument("--train", default="00,01,02,03,04,05,06,07",
                   help="training sequences (default 00-07, KITTI's); TartanAir trajectories by their full ids, "
                   "e.g. office/Easy/P000,office/Easy/P001")
    v.add_argument("--val", default="08", help="validation sequences: each checkpoint is scored on them and the best one "
                   "is tested (default 08; '' tests the last step's weights)")
    v.add_argument("--test", default="09,10", help="test sequences, scored once (default 09,10)")
    v.add_argument("--checkpoint", default=None, help="pretrained weights with a flow encoder (ours or the reference .pth.tar)")
    v.add_argument("--freeze", action="store_true", help="freeze the encoder, train the pose head only")
    v.add_argument("--width", type=positive_float, default=0.25, help="encoder width when training from scratch (default 0.25)")
    v.add_argument("--size", type=image_size, default=(64, 192), help="flow input WIDTHxHEIGHT (default 192x64; the reference: 160x112)")
    v.add_argument("--steps", type=positive_int, default=200, help="optimiser steps (default 200; the reference: 30000)")
    v.add_argument("--batch-size", type=positive_int, default=16, help="frame pairs per batch (default 16; the reference: 64)")
    v.add_argument("--lr", type=positive_float, default=2e-4, help="Adam learning rate (default 2e-4, the reference's)")
    v.add_argument("--seed", type=nonneg_int, default=0, help="seed (default 0)")
    v.add_argument("--save-every", type=positive_int, default=100, help="steps between checkpoints (default 100)")
    v.add_argument("--keep-last", type=nonneg_int, default=3, help="checkpoints kept (default 3; 0 keeps all)")
    _no_amp(v)
    _resume(v, "a step")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    _runtime(v)
    export_command.add_arguments(sub.add_parser("export", help=export_command.SUMMARY, description=export_command.DESCRIPTION))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.given = given_flags(parser, argv)
    if args.task in ("racing", "drone", "vo") and args.data is None and args.config is None:
        parser.error("--data is required (or --config, a run's config.json)")
    if args.task in ("evaluate", "predict", "export"):
        take_checkpoint(args, parser.error)
    if args.task in ("evaluate", "predict"):
        if args.old_data is not None:
            parser.error(f"the set is given as --data {args.old_data}, not as a positional argument")
        if args.data is None:
            parser.error("--data is required")
    handlers = {"export": export_command.run, "vo": _vo, "evaluate": _evaluate, "predict": _predict}
    try:
        return handlers.get(args.task, _fine_tune)(args)
    except Stopped as e:
        print(f"compass.finetune: {e}", file=sys.stderr)
        return 128 + int(getattr(signal, str(e).split(":")[0], signal.SIGTERM))
    except ERRORS as e:
        return fail("compass.finetune", e)


def regression_config(args: argparse.Namespace) -> RegressionConfig:
    """The run's configuration: the task's defaults (or, with --scale paper, the reference's),
    or a run's config.json (--config); then each flag given."""
    if args.config is not None:
        cfg: RegressionConfig = _from_config(args, RegressionConfig)
        return cfg
    task = get_task(args.task)
    s: TrainingSettings = task.paper if args.scale == "paper" else task.defaults
    size = args.size or s.size
    if size is None:  # the short side set to s.short_side, the aspect of the set's images kept
        first = annotated_clips(args.data, task.annotations[getattr(args, "split", task.default_split)][0], task)
        if not first:
            raise ValueError(f"{args.data}: no training clips to take the image size from")
        h, w = first_image_size(args.data, first[0])
        size = (s.short_side, round(s.short_side * w / h)) if h <= w else (round(s.short_side * h / w), s.short_side)
    base = RegressionConfig(task=task.name, data=str(args.data), split=getattr(args, "split", task.default_split),
                            width=s.width, size=size, batch_size=s.batch_size, epochs=s.epochs, lr=s.lr,
                            lr_milestones=s.lr_milestones, loss=s.loss, crop_scale=s.crop_scale)
    given: RegressionConfig = _with_given(base, args)
    return given


# Flags whose destination is not the config's field of the same name.
_NOT_SETTINGS = {"task", "config", "out", "resume", "quiet", "repeats", "scale", "given"}


def _with_given(base: Any, args: argparse.Namespace) -> Any:
    """`base` (a config dataclass) with the field of every flag the command line gives set to
    its value (``--no-amp`` sets ``amp``)."""
    fields = {f.name for f in dataclasses.fields(base)}
    values: dict[str, Any] = {}
    # Parsed by main, `given` names the flags on the command line; arguments parsed elsewhere
    # give every flag that has a value (the parser's defaults are the configs').
    given = getattr(args, "given", None)
    if given is None:
        given = {k for k, v in vars(args).items() if v is not None and not (k == "no_amp" and v is False)}
    for dest in given - _NOT_SETTINGS:
        name, value = ("amp", not args.no_amp) if dest == "no_amp" else (dest, getattr(args, dest))
        if name in fields:
            values[name] = str(value) if isinstance(value, Path) else value
    return dataclasses.replace(base, **values)


def _from_config(args: argparse.Namespace, kind: Any) -> Any:
    """`kind` (a config dataclass) from a run's config.json, each flag the command line gives
    overriding its field.

    Raises:
        ValueError: The file cannot be read or holds another kind of run.
    """
    try:
        values = json.loads(Path(args.config).read_text())
        fields = {f.name for f in dataclasses.fields(kind)}
        cfg = _with_given(kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in fields}), args)
        if "task" in fields and cfg.task != args.task:
            raise ValueError(f"it is a {cfg.task} run, not {args.task}")
        return cfg
    except (OSError, TypeError, ValueError) as e:
        raise ValueError(f"--config {args.config}: {e}") from None


def _quiet_log(message: str) -> None:
    """What ``--quiet`` still prints of a run's log: what it removed, skipped or resumed from."""
    if message.startswith(("--resume none", "skipping checkpoint", "resumed")):
        print(message)


def _fine_tune(args: argparse.Namespace) -> int:
    cfg = regression_config(args)
    task = get_task(cfg.task)
    results = []
    for k in range(args.repeats):
        out = args.out if args.repeats == 1 else args.out / f"run{k}"
        if args.quiet:
            mode = "frozen encoder, head trained" if cfg.freeze else "full fine-tuning"
            print(f"compass.finetune {cfg.task} ({mode}; encoder from {cfg.checkpoint or 'scratch'}; seed {cfg.seed + k}): "
                  f"{out}, every setting in {out / 'config.json'}")
        results.append(run(replace(cfg, seed=cfg.seed + k), out, resume=_resume_mode(args), progress=not args.quiet,
                           log=_quiet_log if args.quiet else print))
    key = task.primary
    mode = "frozen encoder" if cfg.freeze else "fine-tuned"
    summary: dict[str, Any] = {"task": cfg.task, "split": cfg.split, "mode": mode, "checkpoint": cfg.checkpoint or "scratch",
                               "metric": key, "runs": results}
    for label, name in (("test, at the epoch chosen on validation", f"test_{key}"),
                        ("validation, best epoch", f"best_val_{key}"), ("constant predictor, test", f"const_test_{key}")):
        m, s = mean_std([r[name] for r in results])
        summary[name] = {"mean": m, "std": s}
        print(f"{cfg.task} ({mode}, {len(results)} run(s)), {label}: {key} {m:.4f} +- {s:.4f}")
    write_json_atomic(args.out / "summary.json", summary)
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    result = evaluate(args.checkpoint, args.data, args.ann, args.split, args.device, args.threads, args.batch_size)
    written = ""
    if args.out is not None:
        target = output_file(args.out, "evaluation.json", (".json",))
        write_json_atomic(target, result)
        written = f"; written to {target}"
    print(f"{result['task']} on {result['clips']} clips of {args.data} ({result['checkpoint']}): "
          + ", ".join(f"{k} {v:.4f}" for k, v in result["metrics"].items()) + written)
    return 0


def _predict(args: argparse.Namespace) -> int:
    rows, weights = predict(args.checkpoint, args.data, args.ann, args.split, args.device, args.threads, args.batch_size)
    target = None if args.out is None else output_file(args.out, f"predictions.{args.format}", (".csv", ".json"))
    if target is not None:
        args.format = target.suffix.lower().lstrip(".")  # --out preds.json writes JSON
    if target is not None and args.format == "json":
        write_json_atomic(target, {"checkpoint": str(weights), "predictions": rows})
    else:
        text = io.StringIO()
        fields = list(dict.fromkeys(k for r in rows for k in r))
        writer = csv.DictWriter(text, fields, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        if target is None:
            sys.stdout.write(text.getvalue())
        else:
            write_text_atomic(target, text.getvalue())
    if target is not None:
        print(f"wrote {len(rows)} predictions of {weights} to {target}")
    return 0


def _vo(args: argparse.Namespace) -> int:

    def seqs(text: str) -> tuple[str, ...]:
        return tuple(s for s in text.split(",") if s)

    if args.config is not None:
        for name in ("train", "val", "test"):
            setattr(args, name, seqs(getattr(args, name)))
        cfg = _from_config(args, VOConfig)
    else:
        cfg = VOConfig(data=str(args.data), train=seqs(args.train), test=seqs(args.test), val=seqs(args.val),
                       checkpoint=args.checkpoint, freeze=args.freeze, width=args.width, size=args.size,
                       steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed, save_every=args.save_every,
                       keep_last=args.keep_last, device=args.device, amp=not args.no_amp, threads=args.threads)
    if not Path(cfg.data).exists():
        raise FileNotFoundError(f"--data {cfg.data}: no such folder")
    if args.quiet:
        print(f"compass.finetune vo: {args.out} (every setting in {args.out / 'config.json'})")
    results = run_vo(cfg, args.out, resume=_resume_mode(args), progress=not args.quiet,
                     log=_quiet_log if args.quiet else print)
    for seq in cfg.test:
        for protocol in ("devkit", "reference"):
            r = results[seq][protocol]
            if r.get("t_rel") is not None:
                print(f"{seq}: t_rel {r['t_rel']:.2f} % r_rel {r['r_rel']:.2f} deg/100m [protocol={protocol} scale=per-frame]")
            elif "t_rel" in r:  # a sequence too short for KITTI's segments: its note and ATE instead
                ate = r.get("ate")
                print(f"{seq}: {r.get('note', 't_rel not defined')}" + (f"; ATE {ate:.3f} m" if isinstance(ate, float) else "")
                      + f" [protocol={protocol} scale=per-frame]")
    print(f"estimates in {args.out} (estimate_SEQ_motion.txt, _kitti.txt, _tum.txt); scores in {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
