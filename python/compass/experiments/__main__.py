"""``python -m compass.experiments NAME``: run one of the paper's comparisons on the built-in
world and write ``OUT/NAME.md`` (tables, with the command, version, machine and wall time
behind them) and its figures. Checkpoints and runs are kept in ``--work`` and reused: an
interrupted experiment continues where it stopped, and experiments share pretrained models."""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

from compass.experiments.settings import SCALES
from compass.experiments.tables import EXPERIMENTS
from compass.experiments.workspace import Workspace
from compass.utils.cli import positive_int
from compass.utils.files import write_text_atomic


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m compass.experiments", description=__doc__)
    p.add_argument("name", choices=[*EXPERIMENTS, "all"],
                   help="steering-table (methods on seen/unseen tracks), rgb-ablation (train/val curves of COMPASS, "
                   "RGB-only, Scratch), drone-efficiency (10-100 %% of the drone data), vo (KITTI-layout 09/10), "
                   "pretraining-study (pretraining length, data, resolution, width and downstream data, one at a time), or all")
    scale = p.add_mutually_exclusive_group()
    scale.add_argument("--quick", action="store_true", help="minutes: tiny sets and runs, every cell filled (the test suite's)")
    scale.add_argument("--gpu", action="store_true", help="the paper's scale, for a CUDA machine (hours)")
    p.add_argument("--out", type=Path, default=Path("results"), help="where NAME.md and the figures go (default results/)")
    p.add_argument("--work", type=Path, default=Path("runs/experiments"),
                   help="where data, checkpoints and runs are kept and reused (default runs/experiments/; a scale has "
                   "its own subfolder)")
    p.add_argument("--repeats", type=positive_int, default=None, help="fine-tuning runs per cell (default: the scale's; full: 5)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="auto (default) picks CUDA when available")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    name = "quick" if args.quick else "gpu" if args.gpu else "full"
    scale = SCALES[name]
    if args.repeats is not None:
        scale = replace(scale, repeats=args.repeats)
    ws = Workspace(args.work / name, scale, args.device)
    names = list(EXPERIMENTS) if args.name == "all" else [args.name]
    for experiment in names:
        started = time.perf_counter()
        report = EXPERIMENTS[experiment](ws)
        wall = time.perf_counter() - started
        args.out.mkdir(parents=True, exist_ok=True)
        for png, draw in report.figures.items():
            draw(args.out / png)
        write_text_atomic(args.out / f"{experiment}.md", _markdown(experiment, report, name, wall, argv))
        print(f"{experiment}: wrote {args.out / (experiment + '.md')} ({wall / 60:.1f} min)")
    return 0


def _markdown(experiment: str, report: object, scale: str, wall: float, argv: list[str] | None) -> str:
    import torch

    from compass import __version__
    from compass.pretrain import git_commit

    command = "python -m compass.experiments " + shlex.join(argv if argv is not None else sys.argv[1:])
    lines = [f"# {getattr(report, 'title')}", "",
             f"- command: `{command}` (scale `{scale}`)",
             f"- compass {__version__}, git {git_commit()}, torch {torch.__version__}",
             f"- machine: {platform.platform()}, {os.cpu_count()} CPU cores"
             + (f", {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ", no GPU"),
             f"- wall time: {wall / 60:.1f} min (jobs found finished in the work folder are reused, not timed)", ""]
    for section in getattr(report, "sections"):
        lines += [section, ""]
    for png in getattr(report, "figures"):
        lines += [f"![{png}]({png})", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
