"""``python -m compass.finetune TASK``: fine-tune a pretrained encoder for vehicle steering
(``racing``) or drone velocity (``drone``)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from compass.errors import LoaderError
from compass.finetune.task import RegressionConfig, mean_std, run
from compass.utils.cli import fraction, nonneg_int, positive_float, positive_int
from compass.utils.files import write_json_atomic

# Reference normalisation ranges of the drone velocities (docs/reference.md, section 6.2): vx, vy, vz, vyaw.
DRONE_LO = np.array([-1.0, -3.0, -3.0, -1.0], np.float32)
DRONE_HI = np.array([7.0, 3.0, 3.0, 1.0], np.float32)
AXES = ("vx_m_s", "vy_m_s", "vz_m_s", "vyaw_rad_s")


def drone_normalize(v: np.ndarray) -> np.ndarray:
    return np.asarray(2 * (v - DRONE_LO) / (DRONE_HI - DRONE_LO) - 1, np.float32)


def drone_denormalize(v: np.ndarray) -> np.ndarray:
    return np.asarray((v + 1) / 2 * (DRONE_HI - DRONE_LO) + DRONE_LO)


def racing_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    return {"val_l1": float(np.abs(pred[:, 0] - target[:, 0]).mean())}


def drone_metrics(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    err = np.abs(drone_denormalize(pred) - drone_denormalize(target)).mean(axis=0)
    return {f"val_mae_{a}": float(e) for a, e in zip(AXES, err)} | {"val_mae_mean": float(err.mean())}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="the set's folder (python -m compass.synth racing/drone writes one)")
    p.add_argument("--out", type=Path, required=True, help="where config.json, metrics.csv, checkpoints/ and curves.png go")
    p.add_argument("--checkpoint", default=None,
                   help="pretrained weights: ours (OUT/checkpoints/step_S.safetensors) or the reference .pth.tar; default: from scratch")
    p.add_argument("--freeze", action="store_true", help="freeze the encoder and train the head only (default: fine-tune all)")
    p.add_argument("--width", type=positive_float, default=0.25, help="encoder width when training from scratch (a checkpoint brings its own)")
    p.add_argument("--size", default="64x64", help="input HxW (the reference uses 224x224)")
    p.add_argument("--epochs", type=positive_int, default=5, help="epochs (default 5)")
    p.add_argument("--batch-size", type=positive_int, default=16, help="clips per batch")
    p.add_argument("--lr", type=positive_float, default=1e-3,
                   help="Adam learning rate (default 1e-3 for the CPU-sized default; the reference, at 224x224 "
                   "with a full-width encoder: 1e-4)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of initialisation and shuffling")
    p.add_argument("--no-resume", action="store_true", help="start afresh even if OUT has checkpoints")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m compass.finetune", description=__doc__)
    sub = parser.add_subparsers(dest="task", required=True, metavar="TASK")
    r = sub.add_parser("racing", help="steering in [0, 1] from 2-frame RGB clips (L1 by default)",
                       description="Vehicle steering: RGB encoder + MLP, the last frame's steering of 2-frame clips.")
    _common(r)
    r.add_argument("--split", default="unseen", choices=["seen", "unseen"],
                   help="seen: test on the training tracks; unseen: on tracks never trained on (default)")
    r.add_argument("--loss", default="l1", choices=["l1", "mse"], help="l1 as the paper (the reference code used MSE)")
    r.add_argument("--runs", type=positive_int, default=1, help="independent runs (the paper's Table I: 5), reporting mean and std of L1")
    d = sub.add_parser("drone", help="velocity (vx, vy, vz, vyaw) from 3-frame RGB clips, per-axis errors in m/s",
                       description="Drone navigation: RGB encoder + MLP, normalised with the reference ranges.")
    _common(d)
    d.add_argument("--data-fraction", type=fraction, default=1.0, help="share of the training clips used (data-efficiency sweeps)")
    d.add_argument("--loss", default="mse", choices=["l1", "mse"], help="on normalised velocities (the reference: MSE)")
    v = sub.add_parser("vo", help="visual odometry on flow: flow encoder + pose head, KITTI metric on test sequences",
                       description="Visual odometry: trains on flow of KITTI-layout sequences (python -m compass.synth kitti "
                       "writes them; image-only sequences get DIS flow), chains the predicted motions of the test sequences "
                       "and scores them with the KITTI metric (per-frame scale, devkit and reference protocols).")
    v.add_argument("--data", type=Path, required=True, help="a KITTI-layout root (sequences/XX, poses/XX.txt)")
    v.add_argument("--out", type=Path, required=True, help="where config.json, metrics.csv, checkpoints/ and results.json go")
    v.add_argument("--train", default="00,01,02,03,04,05,06,07,08", help="training sequences (default 00-08)")
    v.add_argument("--test", default="09,10", help="test sequences (default 09,10)")
    v.add_argument("--checkpoint", default=None, help="pretrained weights with a flow encoder (ours or the reference .pth.tar)")
    v.add_argument("--freeze", action="store_true", help="freeze the encoder, train the pose head only")
    v.add_argument("--width", type=positive_float, default=0.25, help="encoder width when training from scratch")
    v.add_argument("--size", default="64x192", help="flow input HxW (the reference: 112x160)")
    v.add_argument("--steps", type=positive_int, default=200, help="optimiser steps (the reference: 30000)")
    v.add_argument("--batch-size", type=positive_int, default=16, help="frame pairs per batch (the reference: 64)")
    v.add_argument("--lr", type=positive_float, default=2e-4, help="Adam learning rate (the reference: 2e-4)")
    v.add_argument("--seed", type=nonneg_int, default=0, help="seed")
    v.add_argument("--save-every", type=positive_int, default=100, help="steps between checkpoints (resume continues from the last)")
    v.add_argument("--no-resume", action="store_true", help="start afresh even if OUT has checkpoints")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    e = sub.add_parser("export", help="export a trained encoder to ONNX (checked with onnxruntime when installed)",
                       description="Export the encoder of a checkpoint to ONNX and check it against torch.")
    e.add_argument("checkpoint", help="a checkpoint (.safetensors with its sidecar, or a reference .pth.tar)")
    e.add_argument("--modality", default="rgb", help="which encoder (rgb, depth, flow, seg)")
    e.add_argument("--size", default="64x64", help="input HxW of the exported graph")
    e.add_argument("--frames", type=positive_int, default=1, help="frames (T) of the input clip")
    e.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    args = parser.parse_args(argv)
    if args.task == "export":
        return _export(args)
    if args.task == "vo":
        return _vo(args)
    try:
        h, w = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        parser.error(f"--size must look like 64x64, got {args.size!r}")
    if args.task == "racing":
        cfg = RegressionConfig(task="racing", data=str(args.data), train_ann=f"racing_{args.split}_train_ann.json",
                               val_ann=f"racing_{args.split}_test_ann.json", target="steering", outputs=1,
                               clip_len=2, loss=args.loss)
        metrics, normalize, runs = racing_metrics, None, args.runs
    else:
        cfg = RegressionConfig(task="drone", data=str(args.data), train_ann="drone_train_ann.json",
                               val_ann="drone_val_ann.json", target="vel", outputs=4, clip_len=3, loss=args.loss,
                               data_fraction=args.data_fraction)
        metrics, normalize, runs = drone_metrics, drone_normalize, 1
    cfg = replace(cfg, checkpoint=args.checkpoint, freeze=args.freeze, width=args.width, size=(h, w),
                  epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed)
    try:
        results = []
        for k in range(runs):
            out = args.out if runs == 1 else args.out / f"run{k}"
            results.append(run(replace(cfg, seed=cfg.seed + k), out, metrics, normalize, resume=not args.no_resume, progress=True))
    except (LoaderError, ValueError) as e:
        print(f"compass.finetune: error: {e}", file=sys.stderr)
        return 2
    key = "val_l1" if args.task == "racing" else "val_mae_mean"
    mode = "frozen encoder" if args.freeze else "fine-tuned"
    summary: dict[str, Any] = {"task": args.task, "mode": mode, "checkpoint": args.checkpoint or "scratch",
                               "metric": key, "runs": results}
    for label, name in (("last epoch", key), ("best epoch", f"best_{key}"), ("constant predictor", f"const_{key}")):
        m, s = mean_std([r[name] for r in results])
        summary[name] = {"mean": m, "std": s}
        print(f"{args.task} ({mode}, {len(results)} run(s)), {label}: {key} {m:.4f} +- {s:.4f}")
    write_json_atomic(args.out / "summary.json", summary)
    return 0


def _size(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def _vo(args: argparse.Namespace) -> int:
    from compass.finetune.vo import VOConfig, run_vo

    cfg = VOConfig(data=str(args.data), train=tuple(args.train.split(",")), test=tuple(args.test.split(",")),
                   checkpoint=args.checkpoint, freeze=args.freeze, width=args.width, size=_size(args.size),
                   steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed, save_every=args.save_every)
    try:
        results = run_vo(cfg, args.out, resume=not args.no_resume, progress=not args.quiet)
    except (LoaderError, ValueError) as e:
        print(f"compass.finetune: error: {e}", file=sys.stderr)
        return 2
    for seq in cfg.test:
        for protocol in ("devkit", "reference"):
            r = results[seq][protocol]
            if "t_rel" in r:
                print(f"{seq}: t_rel {r['t_rel']:.2f} % r_rel {r['r_rel']:.2f} deg/100m [protocol={protocol} scale=per-frame]")
    print(f"estimates in {args.out} (estimate_SEQ_motion.txt, _kitti.txt, _tum.txt); scores in {args.out / 'results.json'}")
    return 0


def _export(args: argparse.Namespace) -> int:
    import torch

    from compass.export import export_onnx
    from compass.finetune.task import load_encoder

    try:
        encoder, _ = load_encoder(args.checkpoint, args.modality, 1.0)
    except (LoaderError, ValueError) as e:
        print(f"compass.finetune: error: {e}", file=sys.stderr)
        return 2
    from compass.models.encoders import MODALITY_CHANNELS

    h, w = _size(args.size)
    example = torch.randn(1, MODALITY_CHANNELS[args.modality], args.frames, h, w)
    diff = export_onnx(encoder, example, args.out)
    check = "onnxruntime not installed: not checked" if diff is None else f"onnxruntime matches torch within {diff:.1e}"
    print(f"wrote {args.out} ({check})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
