"""The training steps users wait for, against the CPU's own arithmetic, at 1 and 2 threads.

Three steps on synthetic batches (no loader, so the step alone is timed), each a forward pass,
the backward pass and the fused Adam update:

- ``pretrain``: the default pretraining step (the ``compass`` preset, width 0.25, batch 8, 4
  steps of RGB, depth and flow at 64x64);
- ``racing``: the racing fine-tuning step (RGB encoder and MLP head, batch 16, 5 frames at
  48x48);
- ``vo``: the visual-odometry step (flow encoder and pose head, batch 16, 2 frames at 64x64).

For each and each thread count: ms a step (median of the rounds), clips/s, GFLOP a step from
torch's flop counter and the GFLOP/s that makes; beside them the float32 and bfloat16 rates of a
2048x2048 matmul measured in the same process, so that a step's GFLOP/s reads as a share of
what the cores can do. ``--precision`` runs the steps as the pretraining would
(``compass.training.Precision``). ``--baseline REF`` times the same steps of another commit
(a git worktree of REF, made under ``bench-data/``, given this build's native extension, which
the steps do not call) in alternate rounds, in child processes of the same run, and prints the
ratios.

    python benches/step_speed.py                       # make bench-step
    python benches/step_speed.py --baseline HEAD~3 --rounds 5
    python benches/step_speed.py --smoke               # a tiny run, what the test suite does
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
STEPS = ("pretrain", "racing", "vo")


def matmul_rate(dtype: Any, n: int, repeats: int) -> float:
    """GFLOP/s of an n x n matmul in `dtype` (best of `repeats`). A CPU without bfloat16
    instructions emulates it at a few GFLOP/s: there a 512 x 512 one says as much, in a fraction
    of the time a 2048 x 2048 one would take."""
    import torch

    if n > 512 and matmul_rate(dtype, 512, 1) < 20:
        n = 512
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def make_step(name: str, smoke: bool, precision: str) -> tuple[Callable[[], None], int]:
    """A closure that runs one training step of `name`, and the clips it trains on."""
    import torch

    from compass.finetune.task import RegressionModel
    from compass.finetune.vo import PoseHead, vo_loss
    from compass.methods import method_config
    from compass.models.encoders import create_encoder
    from compass.models.graph import MultimodalGraph
    from compass.training import Precision, make_optimizer, optimiser_step

    prec = Precision.choose("cpu", amp=precision == "bf16", amp_cpu=precision == "bf16")
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    width = 0.125 if smoke else 0.25
    if name == "pretrain":
        b, n, s = (2, 3, 32) if smoke else (8, 4, 64)
        model: torch.nn.Module = MultimodalGraph(method_config("compass", width=width)).train()
        data = {"rgb": torch.randint(0, 255, (b, n, 3, 1, s, s), dtype=torch.uint8, generator=g),
                "depth": torch.rand(b, n, 1, 1, s, s, generator=g),
                "flow": torch.randn(b, n, 2, 1, s, s, generator=g), "same_moment": torch.eye(b, dtype=torch.bool)}

        def loss() -> torch.Tensor:
            out: torch.Tensor = model(data)["loss"]
            return out
    elif name == "racing":
        b, t, s = (2, 3, 32) if smoke else (16, 5, 48)
        model = RegressionModel(create_encoder("resnet18_2d3d", "rgb", width=width), 1).train()
        x, y = torch.randn(b, 3, t, s, s, generator=g), torch.randn(b, 1, generator=g)

        def loss() -> torch.Tensor:
            return torch.nn.functional.l1_loss(model(x).float(), y)
    else:
        b, t, s = (2, 2, 32) if smoke else (16, 2, 64)
        model = PoseHead(create_encoder("resnet18_2d3d", "flow", width=width)).train()
        x, y = torch.randn(b, 2, t, s, s, generator=g), torch.randn(b, 6, generator=g)

        def loss() -> torch.Tensor:
            return vo_loss(model(x).float(), y)
    from compass import training

    # The layout the training loops use, where the build has one (an older baseline may not).
    fast_layout = getattr(training, "fast_layout", None)
    if fast_layout is not None:
        fast_layout(model, torch.device("cpu"))
    opt = make_optimizer(model, 1e-3, 1e-5)

    def step() -> None:
        optimiser_step(opt, prec, loss)

    return step, b


def step_flops(step: Callable[[], None]) -> float:
    """GFLOP of one step (forward and backward), by torch's flop counter."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        step()
    return counter.get_total_flops() / 1e9


def measure(threads: int, rounds: int, steps_per_round: int, smoke: bool, precision: str) -> dict[str, Any]:
    """Every step at `threads` torch threads: the medians and the matmul rates."""
    import torch

    torch.set_num_threads(threads)
    n = 256 if smoke else 2048
    out: dict[str, Any] = {"threads": threads, "precision": precision,
                           "matmul_fp32_gflops": matmul_rate(torch.float32, n, 3),
                           "matmul_bf16_gflops": matmul_rate(torch.bfloat16, n, 3)}
    for name in STEPS:
        step, clips = make_step(name, smoke, precision)
        step()  # first step: allocations, oneDNN's kernel choice
        gflop = step_flops(step)
        times = []
        for _ in range(rounds):
            t = time.perf_counter()
            for _ in range(steps_per_round):
                step()
            times.append((time.perf_counter() - t) / steps_per_round)
        ms = 1e3 * statistics.median(times)
        out[name] = {"ms": ms, "clips_per_s": clips / ms * 1e3, "gflop": gflop, "gflops": gflop / ms * 1e3,
                     "rounds_ms": [round(1e3 * x, 2) for x in times]}
    return out


def child(args: argparse.Namespace) -> None:
    print(json.dumps(measure(args.threads_one, args.rounds_per_child, args.steps, args.smoke, args.precision)))


def run_child(python_dir: Path, threads: int, args: argparse.Namespace) -> dict[str, Any]:
    """One measurement in a fresh process with `python_dir` first on the path."""
    env = {**os.environ, "PYTHONPATH": f"{python_dir}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, __file__, "--child", "--threads-one", str(threads), "--rounds-per-child", "1",
           "--steps", str(args.steps), "--precision", args.precision, *(["--smoke"] if args.smoke else [])]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{python_dir}: the step failed:\n{done.stderr[-2000:]}")
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def worktree(ref: str) -> Path:
    """A worktree of `ref` under bench-data/ (made once per commit)."""
    sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", ref], capture_output=True, text=True, check=True).stdout.strip()
    path = REPO / "bench-data" / f"step-baseline-{sha[:10]}"
    if not path.exists():
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), sha], check=True,
                       capture_output=True)
    # The steps never call the native loader, but its modules import it: the worktree gets this
    # build's extension (the timed code is the baseline's Python and torch's kernels).
    for so in (REPO / "python" / "compass").glob("_loader*.so"):
        shutil.copy2(so, path / "python" / "compass" / so.name)
    return path / "python"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", default="1,2", help="torch thread counts, comma-separated (default 1,2)")
    p.add_argument("--rounds", type=int, default=3, help="rounds; the median step is reported (default 3)")
    p.add_argument("--steps", type=int, default=4, help="steps timed per round (default 4)")
    p.add_argument("--precision", choices=["fp32", "bf16"], default="fp32",
                   help="fp32, or bf16 autocast (pays only on CPUs with AMX or AVX-512 BF16)")
    p.add_argument("--baseline", default=None, help="a git ref whose steps are timed in alternate rounds beside these")
    p.add_argument("--smoke", action="store_true", help="tiny steps and matmuls, one round: checks that it runs")
    p.add_argument("--json", type=Path, default=None, help="also write every figure to this file")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--threads-one", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--rounds-per-child", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args)
        return
    if args.smoke:
        args.rounds, args.steps = 1, 1
    counts = [int(t) for t in args.threads.split(",") if t.strip()]
    builds = {"this build": REPO / "python"}
    if args.baseline:
        builds = {f"baseline {args.baseline}": worktree(args.baseline), **builds}
    results: dict[str, dict[int, list[dict[str, Any]]]] = {b: {t: [] for t in counts} for b in builds}
    for r in range(args.rounds):
        order = list(builds) if r % 2 == 0 else list(builds)[::-1]
        for threads in counts:
            for b in order:
                results[b][threads].append(run_child(builds[b], threads, args))
    summary: dict[str, Any] = {}
    for b, by_threads in results.items():
        for threads, runs in by_threads.items():
            fp32 = statistics.median(x["matmul_fp32_gflops"] for x in runs)
            bf16 = statistics.median(x["matmul_bf16_gflops"] for x in runs)
            print(f"{b}, {threads} thread(s), {args.precision}: matmul {fp32:.0f} GFLOP/s fp32, {bf16:.0f} bf16")
            for name in STEPS:
                ms = statistics.median(x[name]["ms"] for x in runs)
                gflop = runs[0][name]["gflop"]
                clips = statistics.median(x[name]["clips_per_s"] for x in runs)
                summary[f"{b}|{threads}|{name}"] = ms
                print(f"  {name:<9} {ms:8.1f} ms a step, {clips:6.1f} clips/s, {gflop:6.2f} GFLOP, "
                      f"{gflop / ms * 1e3:6.1f} GFLOP/s ({100 * gflop / ms * 1e3 / fp32:.0f} % of the fp32 matmul)")
    if args.baseline:
        base = f"baseline {args.baseline}"
        for threads in counts:
            for name in STEPS:
                ratios = [a[name]["ms"] / b[name]["ms"] for a, b in zip(results[base][threads], results["this build"][threads],
                                                                      strict=True)]
                print(f"{name} at {threads} thread(s): this build is {statistics.median(ratios):.2f}x the baseline "
                      f"(rounds: {' '.join(f'{x:.2f}' for x in ratios)})")
    if args.json:
        args.json.write_text(json.dumps({"results": results, "summary": summary}, indent=1))


if __name__ == "__main__":
    main()
