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
import resource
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


def make_step(name: str, smoke: bool, precision: str, compile: bool = False) -> tuple[Callable[[], None], int, Any]:
    """A closure that runs one training step of `name`, the clips it trains on and the model
    (with `compile`, the closure runs it through ``torch.compile``: inductor, or aot_eager in a
    smoke run)."""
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
        model: Any = MultimodalGraph(method_config("compass", width=width)).train()
        data = {"rgb": torch.randint(0, 255, (b, n, 3, 1, s, s), dtype=torch.uint8, generator=g),
                "depth": torch.rand(b, n, 1, 1, s, s, generator=g),
                "flow": torch.randn(b, n, 2, 1, s, s, generator=g), "same_moment": torch.eye(b, dtype=torch.bool)}

        def loss() -> torch.Tensor:
            out: torch.Tensor = net(data)["loss"]
            return out
    elif name == "racing":
        b, t, s = (2, 3, 32) if smoke else (16, 5, 48)
        model = RegressionModel(create_encoder("resnet18_2d3d", "rgb", width=width), 1).train()
        x, y = torch.randn(b, 3, t, s, s, generator=g), torch.randn(b, 1, generator=g)

        def loss() -> torch.Tensor:
            return torch.nn.functional.l1_loss(net(x).float(), y)
    else:
        b, t, s = (2, 2, 32) if smoke else (16, 2, 64)
        model = PoseHead(create_encoder("resnet18_2d3d", "flow", width=width)).train()
        x, y = torch.randn(b, 2, t, s, s, generator=g), torch.randn(b, 6, generator=g)

        def loss() -> torch.Tensor:
            return vo_loss(net(x).float(), y)
    from compass import training

    # The layout the training loops use, where the build has one (an older baseline may not).
    fast_layout = getattr(training, "fast_layout", None)
    if fast_layout is not None:
        fast_layout(model, torch.device("cpu"))
    opt = make_optimizer(model, 1e-3, 1e-5)
    # (The smoke run checks the compiled path with a backend that traces without generating code.)
    net = torch.compile(model, backend="aot_eager" if smoke else "inductor") if compile else model

    def step() -> None:
        optimiser_step(opt, prec, loss)

    return step, b, model


def step_flops(step: Callable[[], None]) -> float:
    """GFLOP of one step (forward and backward), by torch's flop counter."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        step()
    return counter.get_total_flops() / 1e9


def measure(threads: int, rounds: int, steps_per_round: int, smoke: bool, precision: str, compiled: bool = False) -> dict[str, Any]:
    """Every step at `threads` torch threads: the medians and the matmul rates."""
    import torch

    torch.set_num_threads(threads)
    n = 256 if smoke else 2048
    out: dict[str, Any] = {"threads": threads, "precision": precision,
                           "matmul_fp32_gflops": matmul_rate(torch.float32, n, 3),
                           "matmul_bf16_gflops": matmul_rate(torch.bfloat16, n, 3)}
    for name in STEPS:
        step, clips, model = make_step(name, smoke, precision)
        step()  # first step: allocations, oneDNN's kernel choice
        gflop = step_flops(step)
        floor = conv_floor(model, step, rounds)
        faults_before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        times = step_times(step, rounds, steps_per_round)
        faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults_before) / (rounds * steps_per_round)
        ms = 1e3 * statistics.median(times)
        out[name] = {"ms": ms, "clips_per_s": clips / ms * 1e3, "gflop": gflop, "gflops": gflop / ms * 1e3,
                     "rounds_ms": [round(1e3 * x, 2) for x in times],
                     "page_faults_per_step": faults, **floor}
        if compiled:
            out[name].update(compiled_step(name, smoke, precision, steps_per_round, rounds))
    return out


def conv_floor(model: Any, step: Callable[[], None], rounds: int) -> dict[str, float]:
    """The step's convolutions alone: each call of one step (its input's shape and layout, as
    hooks saw them) timed on its own, forward and backward (input and weight gradients), best of
    `rounds` after a warm-up; summed. A floor for the step as long as its convolutions run in
    these kernels: whatever else is made faster, the step cannot take less."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    calls: list[tuple[torch.nn.Module, torch.Size, bool, bool]] = []

    def record(m: torch.nn.Module, inputs: tuple[torch.Tensor, ...], _out: torch.Tensor) -> None:
        x = inputs[0]
        layout = torch.channels_last_3d if x.dim() == 5 else torch.channels_last
        calls.append((m, x.shape, x.is_contiguous(memory_format=layout) and not x.is_contiguous(), x.requires_grad))

    hooks = [m.register_forward_hook(record) for m in model.modules() if isinstance(m, torch.nn.Conv2d | torch.nn.Conv3d)]
    step()
    for h in hooks:
        h.remove()
    flop_total, seconds = 0.0, 0.0
    for m, shape, channels_last, needs_grad in calls:
        x = torch.randn(shape)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last_3d if x.dim() == 5 else torch.channels_last)
        x.requires_grad_(needs_grad)
        y = m(x)
        g = torch.randn_like(y)
        best = float("inf")
        for _ in range(max(rounds, 2) + 1):
            t = time.perf_counter()
            m(x).backward(g)
            best = min(best, time.perf_counter() - t)
        seconds += best
        # Counted as the step is (torch's counter): what the kernels called compute, so a 3-D
        # kernel run as its one slice that meets a single frame counts that slice.
        counter = FlopCounterMode(display=False)
        with counter:
            m(x).backward(g)
        flop_total += counter.get_total_flops()
    model.zero_grad(set_to_none=True)
    return {"conv_floor_ms": 1e3 * seconds, "conv_calls": len(calls), "conv_gflop": flop_total / 1e9}


def compiled_step(name: str, smoke: bool, precision: str, steps: int, rounds: int) -> dict[str, float]:
    """The same step through torch.compile (inductor): its first step (the compilation) and
    the median step after."""
    step, _, _ = make_step(name, smoke, precision, compile=True)
    t = time.perf_counter()
    step()
    first = time.perf_counter() - t
    step()  # a second compilation happens for some graphs (the optimiser's state appears)
    times = step_times(step, rounds, steps)
    return {"compile_first_step_s": first, "compiled_ms": 1e3 * statistics.median(times)}


def step_times(step: Callable[[], None], rounds: int, steps: int) -> list[float]:
    """Seconds a step, per round of `steps` steps."""
    times = []
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(steps):
            step()
        times.append((time.perf_counter() - t) / steps)
    return times


def child(args: argparse.Namespace) -> None:
    print(json.dumps(measure(args.threads_one, args.rounds_per_child, args.steps, args.smoke, args.precision,
                             args.compile)))


def run_child(python_dir: Path, threads: int, args: argparse.Namespace) -> dict[str, Any]:
    """One measurement in a fresh process with `python_dir` first on the path."""
    env = {**os.environ, "PYTHONPATH": f"{python_dir}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, __file__, "--child", "--threads-one", str(threads), "--rounds-per-child", "1",
           "--steps", str(args.steps), "--precision", args.precision, *(["--smoke"] if args.smoke else []),
           *(["--compile"] if args.compile and python_dir == REPO / "python" else [])]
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
    p.add_argument("--compile", action="store_true",
                   help="also time each step through torch.compile (inductor): its first step, the step after, the "
                        "steps it takes to pay for itself (this build only; minutes on a CPU)")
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
                faults = statistics.median(x[name].get("page_faults_per_step", float("nan")) for x in runs)
                print(f"  {name:<9} {ms:8.1f} ms a step, {clips:6.1f} clips/s, {gflop:6.2f} GFLOP, "
                      f"{gflop / ms * 1e3:6.1f} GFLOP/s ({100 * gflop / ms * 1e3 / fp32:.0f} % of the fp32 matmul), "
                      f"{faults:.0f} page faults a step")
                if "conv_floor_ms" in runs[0][name]:
                    floor = statistics.median(x[name]["conv_floor_ms"] for x in runs)
                    print(f"  {'':<9} its {runs[0][name]['conv_calls']} convolutions alone: {floor:.1f} ms "
                          f"({100 * floor / ms:.0f} % of the step; {runs[0][name]['conv_gflop']:.2f} GFLOP at "
                          f"{runs[0][name]['conv_gflop'] / floor * 1e3:.0f} GFLOP/s): the step is at most "
                          f"{ms / floor:.2f}x faster while they run in these kernels")
                if "compiled_ms" in runs[0][name]:
                    first = statistics.median(x[name]["compile_first_step_s"] for x in runs)
                    cms = statistics.median(x[name]["compiled_ms"] for x in runs)
                    gain = ms - cms
                    even = f"pays for itself after {first / gain * 1e3:.0f} steps" if gain > 0 else "never pays"
                    print(f"  {'':<9} torch.compile: first step {first:.1f} s, then {cms:.1f} ms a step "
                          f"({ms / cms:.2f}x eager): {even}")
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
