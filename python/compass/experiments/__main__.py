"""``python -m compass.experiments NAME``: run one of the paper's comparisons on the built-in
world and write ``OUT/NAME.md`` (tables, with the command, version, machine and wall time
behind them) and its figures. Checkpoints and runs are kept in ``--work`` and reused: an
interrupted experiment continues where it stopped, and experiments share pretrained models."""

from __future__ import annotations

import argparse
import os
import platform
import re
import shlex
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from compass import __version__
from compass.errors import LoaderError
from compass.experiments.evidence import write_rows
from compass.experiments.registry import EXPERIMENTS
from compass.experiments.settings import SCALES
from compass.experiments.workspace import Workspace
from compass.training import Stopped
from compass.utils.cli import Parser, Renamed, fail, positive_int
from compass.utils.files import write_text_atomic
from compass.utils.provenance import git_commit


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m compass.experiments", description=__doc__)
    p.add_argument("name", choices=[*EXPERIMENTS, "all"],
                   help="steering-table (methods on seen/unseen tracks), rgb-ablation (train/val curves of COMPASS, "
                   "RGB-only, Scratch), drone-efficiency (10-100 %% of the drone data), vo (KITTI-layout 09/10), "
                   "pretraining-study (pretraining length, data, resolution, width and downstream data, one at a time); "
                   "the evidence experiments, on a world built for the question, world seeds as the unit: "
                   "evidence-pilot (the pretraining length, from validation on a world that is no unit), evidence-probe "
                   "(linear probes: the primary endpoint), evidence-finetune (fine-tuning); fingerprint (where "
                   "build-to-build differences come from); or all")
    p.add_argument("--scale", default="full", choices=sorted(SCALES),
                   help="quick (minutes: tiny sets and runs, every cell filled; the test suite's), full (default: at most "
                   "an hour per experiment on 2 CPU cores) or gpu (the paper's scale, for a CUDA machine)")
    p.add_argument("--quick", dest="scale", action=Renamed, new="--scale", const="quick")
    p.add_argument("--gpu", dest="scale", action=Renamed, new="--scale", const="gpu")
    p.add_argument("--out", type=Path, default=Path("results"), help="where NAME.md and the figures go (default results/)")
    p.add_argument("--work", type=Path, default=Path("runs/experiments"),
                   help="where data, checkpoints and runs are kept and reused (default runs/experiments/; a scale has "
                   "its own subfolder)")
    p.add_argument("--repeats", type=positive_int, default=None, help="fine-tuning runs per cell (default: the scale's; full: 5)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="auto (default) picks CUDA when available")
    p.add_argument("--world-seeds", default=None, type=_seeds, metavar="SEEDS",
                   help="world seeds, as 0-11 or 0,3,5: another random world of the same spec each. For the evidence "
                   "experiments each is one unit (default: the protocol's, 0-11 at the full scale); an experiment too long "
                   "for one sitting runs in parts (0-3, then 4-7, ...) and a call with them all then reuses every finished "
                   "job. The other experiments take one (the seed of their sets; default 0) and, given several, the first")
    p.add_argument("--allow-dirty", action="store_true",
                   help="run although tracked files have uncommitted changes (recorded in every result row and header); "
                   "without it an experiment refuses, since its results could not be traced to a commit")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch's threads (default: every core); recorded in the results header")
    p.add_argument("--quiet", action="store_true", help="only the line per experiment written (no per-job lines)")
    return p


def _seeds(text: str) -> tuple[int, ...]:
    """``0-11``, ``0,3,5`` or a mix (``0-3,8``): the seeds in the order given, each once."""
    seeds: list[int] = []
    try:
        for part in (v.strip() for v in text.split(",") if v.strip()):
            lo, sep, hi = part.partition("-")
            seeds += range(int(lo), int(hi) + 1) if sep else [int(part)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seeds like 0-11 or 0,1, got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative seeds like 0-11 or 0,1, got {text!r}")
    return tuple(dict.fromkeys(seeds))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    commit = git_commit(ignore=[args.out])  # what it writes there is its output, not a change to its code
    if commit.endswith("-dirty") and not args.allow_dirty:
        return fail("compass.experiments", ValueError(
            f"the checkout has uncommitted changes to tracked files (git {commit}): commit them, so that the results "
            "name the code that made them, or pass --allow-dirty (recorded in every row)"))

    torch.set_num_threads(args.threads or os.cpu_count() or 1)  # explicit, and recorded in every header
    name = args.scale
    scale = SCALES[name]
    if args.repeats is not None:
        scale = replace(scale, repeats=args.repeats)
    world = (args.world_seeds or (0,))[0]
    scale = replace(scale, world=replace(scale.world, seed=world), racing=replace(scale.racing, seed=world),
                    drone=replace(scale.drone, seed=world), kitti=replace(scale.kitti, seed=world))
    log = (lambda _: None) if args.quiet else None
    ws = Workspace(args.work / name, scale, args.device, log=log, scale_name=name, world_seeds=args.world_seeds or (),
                   allow_dirty=commit.endswith("-dirty"))
    names = list(EXPERIMENTS) if args.name == "all" else [args.name]
    for experiment in names:
        started = time.perf_counter()
        try:
            report = EXPERIMENTS[experiment](ws)
        except (ValueError, OSError, LoaderError) as e:
            return fail("compass.experiments", e)
        except Stopped as e:
            print(f"compass.experiments: {e}", file=sys.stderr)
            return 128 + int(getattr(signal, str(e).split(":")[0], signal.SIGTERM))
        wall = time.perf_counter() - started
        args.out.mkdir(parents=True, exist_ok=True)
        for png, draw in report.figures.items():
            draw(args.out / png)
        if report.rows:
            write_rows(args.out / f"{experiment}.csv", report.rows)
        write_text_atomic(args.out / f"{experiment}.md", _markdown(experiment, report, name, wall, argv, ws, commit))
        print(f"{experiment}: wrote {args.out / (experiment + '.md')} ({wall / 60:.1f} min)")
    return 0


def provenance() -> list[str]:
    """What the numbers were computed on: CPU model and ISA, torch and oneDNN, threads."""
    import torch

    cpu, flags = platform.processor() or "unknown CPU", set()
    try:
        info = Path("/proc/cpuinfo").read_text()
        cpu = re.search(r"model name\s*:\s*(.+)", info).group(1).strip()  # type: ignore[union-attr]
        flags = set(re.search(r"flags\s*:\s*(.+)", info).group(1).split())  # type: ignore[union-attr]
    except (OSError, AttributeError):
        pass
    isa = [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16") if f in flags]
    onednn = re.search(r"(?:oneDNN|MKL-DNN) (v[\d.]+)", torch.__config__.show())
    return [f"- CPU: {cpu}, {os.cpu_count()} cores; ISA flags: {' '.join(isa) or 'none of avx2/avx512/amx'}; "
            f"ATen kernels: {torch.backends.cpu.get_cpu_capability()}",
            f"- torch {torch.__version__}, oneDNN {onednn.group(1) if onednn else 'unknown'}; torch threads "
            f"{torch.get_num_threads()} (intra-op), {torch.get_num_interop_threads()} (inter-op); "
            f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"]


def _markdown(experiment: str, report: object, scale: str, wall: float, argv: list[str] | None, ws: Any = None,
              commit: str = "") -> str:
    command = "python -m compass.experiments " + shlex.join(argv if argv is not None else sys.argv[1:])
    lines = [f"# {getattr(report, 'title')}", "",
             f"- command: `{command}` (scale `{scale}`)",
             f"- compass {__version__}, git {commit or git_commit()}, torch {torch.__version__}",
             f"- machine: {platform.platform()}, {os.cpu_count()} CPU cores"
             + (f", {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ", no GPU"),
             *provenance(),
             f"- world seed(s): {', '.join(map(str, ws.world_seeds)) if ws is not None and ws.world_seeds else 'default'}; "
             "checkpoints: the commit that trained each is in the CSV's trained_by column (a reused work folder may hold "
             "older builds')" + ("; RUN WITH UNCOMMITTED CHANGES (--allow-dirty)" if ws is not None and ws.allow_dirty else ""),
             f"- wall time: {wall / 60:.1f} min (jobs found finished in the work folder are reused, not timed)", ""]
    for section in getattr(report, "sections"):
        lines += [section, ""]
    for png in getattr(report, "figures"):
        lines += [f"![{png}]({png})", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
