"""Where build-to-build differences come from: one small fine-tuning job run in fresh processes
that differ in one thing each (torch's thread count, the instruction set torch and oneDNN may
use, a one-ulp change of one initial weight), each recording the hash of its first input batch,
of its initial and final weights, and its first losses.

Equal input and initial hashes with different final ones mean the arithmetic (kernels chosen by
thread count or instruction set, their summation order) moved the result; a one-ulp change that
moves the final weights as far shows how chaotic training is, i.e. that any change of the
arithmetic between builds is enough to change a checkpoint and every number downstream of it.

``python -m compass.experiments fingerprint`` runs it; each child is this module run with
``--child`` in a process of its own (the environment variables that cap the instruction set act
only when set before torch is imported: they are the child's environment from its start).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from compass.data.clips import ClipBatches, annotated_clips
from compass.experiments.report import Report
from compass.models.encoders import create_encoder
from compass.models.heads import RegressionModel
from compass.tasks import get_task
from compass.training import Precision, make_optimizer, optimiser_step

__all__ = ["VARIANTS", "fingerprint"]

# name -> (environment, torch threads, one-ulp change of the first weight)
VARIANTS: dict[str, tuple[dict[str, str], int, bool]] = {
    "1 thread": ({}, 1, False),
    "1 thread, again": ({}, 1, False),
    "2 threads": ({}, 2, False),
    "1 thread, ISA capped (ATen default kernels, oneDNN SSE4.1)": (
        {"ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "SSE41"}, 1, False),
    "1 thread, one weight one ulp up": ({}, 1, True),
}
STEPS = 12


def _digest(arrays: Any) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(a.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _child(data: Path, threads: int, ulp: bool) -> dict[str, Any]:
    torch.set_num_threads(threads)
    task = get_task("racing")
    clips = annotated_clips(data, task.annotations["unseen"][0], task.target, task.clip_len)
    torch.manual_seed(0)
    model = RegressionModel(create_encoder("resnet18_2d3d", "rgb", width=0.25), task.outputs)
    if ulp:
        with torch.no_grad():
            first = next(model.parameters()).view(-1)
            first[0] = float(np.nextafter(np.float32(first[0].item()), np.float32(np.inf)))
    initial = _digest(model.state_dict().values())
    batches = ClipBatches(data, clips, (48, 48), 16, shuffle=True, seed=0, threads=1, outputs=1, to_model=task.to_model)
    optimizer = make_optimizer(model, 1e-3)
    precision = Precision.choose("cpu")
    losses: list[float] = []
    inputs = ""
    model.train()
    try:
        while len(losses) < STEPS:
            for x, y, _ in batches:
                inputs = inputs or _digest([x, y])
                losses.append(float(optimiser_step(optimizer, precision, lambda: (model(x).float() - y).abs().mean())))
                if len(losses) >= STEPS:
                    break
    finally:
        batches.close()
    return {"input": inputs, "initial": initial, "final": _digest(model.state_dict().values()), "losses": losses,
            "capability": torch.backends.cpu.get_cpu_capability()}


def fingerprint(ws: Any) -> Report:
    """Runs every variant in its own process on the scale's racing set; the report compares them."""

    data = ws.racing()
    results: dict[str, dict[str, Any]] = {}
    for name, (env, threads, ulp) in VARIANTS.items():
        out = subprocess.run([sys.executable, "-m", "compass.experiments.fingerprint", "--child", str(data),
                              "--threads", str(threads), *(["--ulp"] if ulp else [])],
                             env={**os.environ, **env, "OMP_NUM_THREADS": str(threads)}, capture_output=True, text=True,
                             check=False)
        if out.returncode != 0:
            raise RuntimeError(f"fingerprint variant {name!r} failed: {out.stderr.strip().splitlines()[-1:]}")
        results[name] = json.loads(out.stdout.strip().splitlines()[-1])
        ws.log(f"fingerprint: {name}: final {results[name]['final']}")
    base = results["1 thread"]
    report = Report("Fingerprint: where build-to-build differences come from")
    rows = []
    for name, r in results.items():
        dloss = max(abs(a - b) for a, b in zip(r["losses"], base["losses"]))
        first = next((k + 1 for k, (a, b) in enumerate(zip(r["losses"], base["losses"])) if a != b), None)
        rows.append([name, r["capability"], r["input"], r["initial"], r["final"], f"{r['losses'][0]:.7f}",
                     f"{r['losses'][-1]:.7f}", "none" if first is None else f"step {first}", f"{dloss:.2e}"])
    report.table(["variant", "ATen kernels", "first batch", "initial weights", "final weights", "loss, step 1",
                  f"loss, step {STEPS}", "first loss that differs from 1 thread", "largest loss difference"], rows,
                 f"One fine-tuning job (Scratch, racing, {STEPS} steps at 48x48, width 0.25), each variant in a fresh "
                 "process; hashes are SHA-256 prefixes of the bytes.")
    report.sections.append(_conclusion(results))
    report.rows = [{"variant": k, **{f: v for f, v in r.items() if f != "losses"},
                    **{f"loss_{i + 1}": v for i, v in enumerate(r["losses"])}} for k, r in results.items()]
    return report


def _conclusion(results: dict[str, dict[str, Any]]) -> str:
    base = results["1 thread"]
    same = [k for k, r in results.items() if r["final"] == base["final"]]
    moved = [k for k in results if k not in same]
    inputs_same = len({r["input"] for r in results.values()}) == 1
    lines = ["## What it shows", "",
             f"- The first batch is {'the same bytes in every variant' if inputs_same else 'NOT the same in every variant'} "
             "(the loader's decoding and augmentation do not depend on torch's threads or instruction set).",
             f"- Final weights equal to one thread's: {', '.join(same)}.",
             f"- Final weights that differ: {', '.join(moved) or 'none'}."]
    init_moved = [k for k, r in results.items() if r["initial"] != base["initial"] and "ulp" not in k]
    if init_moved:
        lines.append(f"- The initial weights already differ in: {', '.join(init_moved)}. The seed fixes the random "
                     "numbers, but the head's orthogonal initialisation is a QR decomposition (LAPACK), whose last bits "
                     "depend on the thread count and on the kernels the CPU's instruction set selects.")
    if moved:
        lines.append("- A different arithmetic (thread count or instruction set) changes the final weights the way a "
                     "one-ulp change of one initial weight does: training amplifies the last bit, so two builds or "
                     "machines that pick other kernels give other checkpoints, and other downstream numbers, from the "
                     "same seed. Results are comparable across builds only as distributions over seeds, which is how "
                     "the evidence experiments report them.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m compass.experiments.fingerprint",
                                description="One fingerprint variant (run by the fingerprint experiment).")
    p.add_argument("--child", type=Path, required=True, help="the racing set")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--ulp", action="store_true", help="move the first weight one ulp up")
    args = p.parse_args(argv)
    print(json.dumps(_child(args.child, args.threads, args.ulp)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
