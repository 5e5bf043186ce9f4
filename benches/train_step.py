"""The default pretraining step on the CPU, on a synthetic batch (no loader): wall time per step
and per optimizer update with Adam's three implementations (per-tensor loop, ``foreach``,
``fused``), interleaved over rounds; optionally the first and second step under
``torch.compile`` of a tiny model; optionally a ``torch.profiler`` table. Figures in
benches/JOURNAL-2026-12.md ("The training step on the CPU").

    python benches/train_step.py --rounds 3
    python benches/train_step.py --profile
    python benches/train_step.py --channels-last  # also the model in channels-last 3-D format
    python benches/train_step.py --compile-backend aot_eager    # or inductor (minutes on a CPU)
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import torch

from compass.methods import method_config
from compass.models.graph import MultimodalGraph


def batch(b: int, n: int, size: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {"rgb": torch.randint(0, 255, (b, n, 3, 1, size, size), dtype=torch.uint8, generator=g),
            "depth": torch.rand(b, n, 1, 1, size, size, generator=g), "flow": torch.randn(b, n, 2, 1, size, size, generator=g),
            "same_moment": torch.eye(b, dtype=torch.bool)}


def model_of(width: float, channels_last: bool = False) -> MultimodalGraph:
    torch.manual_seed(0)
    model = MultimodalGraph(method_config("compass", width=width)).train()
    if channels_last:  # the 3-D convolutions' weights (and so their outputs) channels-last
        for m in model.modules():
            if isinstance(m, torch.nn.Conv3d):
                m.to(memory_format=torch.channels_last_3d)
    return model


def gradient_difference(data: dict[str, torch.Tensor]) -> tuple[float, str]:
    """The largest difference between the channels-last and the contiguous model's gradients
    (same weights, same batch), relative to that tensor's largest gradient, and its name."""
    grads = []
    for channels_last in (False, True):
        model = model_of(0.25, channels_last)
        torch.manual_seed(1)
        model(data)["loss"].backward()
        grads.append({n: p.grad for n, p in model.named_parameters() if p.grad is not None})
    return max(((float((grads[0][n] - g).abs().max() / (grads[0][n].abs().max() + 1e-12)), n)
                for n, g in grads[1].items()))


def stepper(width: float, optimizer: str, data: dict[str, torch.Tensor], channels_last: bool = False) -> tuple[Any, Any]:
    model = model_of(width, channels_last)
    kw = {} if optimizer == "default" else {optimizer: True}
    opt = torch.optim.Adam(model.parameters(), 1e-3, weight_decay=1e-5, **kw)

    def step() -> None:
        out = model(data)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()

    return step, opt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds of each optimizer")
    p.add_argument("--steps", type=int, default=8, help="steps timed per round")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--profile", action="store_true", help="print a torch.profiler table of 5 default steps")
    p.add_argument("--channels-last", action="store_true",
                   help="also time the fused step with the Conv3d weights in channels-last 3-D format (pretraining does not "
                   "use it: its gradients differ from the contiguous step's, benches/JOURNAL-2026-12.md)")
    p.add_argument("--compile-backend", default=None, help="also time a tiny model's first steps under torch.compile")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    data = batch(8, 4, 64)  # the CPU-sized default: batch 8, 4 steps, 64x64, width 0.25
    times: dict[str, list[float]] = {}
    for _ in range(args.rounds):
        kinds = ("default", "foreach", "fused", *(("fused channels-last",) if args.channels_last else ()))
        for kind in kinds:
            step, opt = stepper(0.25, kind.split()[0], data, channels_last=kind.endswith("channels-last"))
            for _ in range(2):
                step()
            t = time.perf_counter()
            for _ in range(args.steps):
                step()
            times.setdefault(f"{kind} step", []).append((time.perf_counter() - t) / args.steps * 1e3)
            t = time.perf_counter()
            for _ in range(20):
                opt.step()
            times.setdefault(f"{kind} update", []).append((time.perf_counter() - t) / 20 * 1e3)
    for k, v in times.items():
        print(f"{k:<30} {' '.join(f'{x:6.1f}' for x in v)} ms")
    if args.channels_last:
        worst, name = gradient_difference(data)
        print(f"channels-last gradients differ from contiguous by up to {100 * worst:.2g} % of a tensor's largest ({name})")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        step, _ = stepper(0.25, "default", data)
        step()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(5):
                step()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))
    if args.compile_backend:
        tiny = batch(2, 3, 32)
        torch.manual_seed(0)
        model = torch.compile(MultimodalGraph(method_config("compass", width=0.125)), backend=args.compile_backend)
        for i in (1, 2):
            t = time.perf_counter()
            model(tiny)["loss"].backward()
            print(f"torch.compile ({args.compile_backend}) step {i}: {time.perf_counter() - t:.2f} s")


if __name__ == "__main__":
    main()
