"""Summarises pretraining runs from their ``OUT/metrics.csv``: steps, the median clips/s after
the first 10 steps (warm-up and compilation excluded), the mean share of the step spent waiting
for the loader, the peak GPU memory (CUDA runs), and each loss and accuracy at the first step and
as the mean of the last 20. benches/gpu_check.sh calls it; benches/JOURNAL-2026-12.md's pretraining
figures come from it.

    python benches/summarise_run.py runs/paper-default runs/legacy-default
"""

from __future__ import annotations

import csv
import statistics
import sys
from pathlib import Path


def summarise(run: Path) -> str:
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    if not rows:
        return f"{run}: no steps logged"
    steady, which = (rows[10:], "median after step 10") if len(rows) > 10 else (rows, "median")
    rate = statistics.median(float(r["clips_per_s"]) for r in steady)
    wait = statistics.mean(float(r["wait_share"]) for r in steady)
    gpu = [float(r["gpu_mem_gib"]) for r in rows if r.get("gpu_mem_gib")]
    mem = f"{max(gpu):.2f} GiB" if gpu else "n/a (not a CUDA run)"
    last = rows[-20:]
    curves = ", ".join(f"{k} {float(rows[0][k]):.3f} -> {statistics.mean(float(r[k]) for r in last):.3f}"
                       for k in rows[0] if k.startswith(("loss", "acc")))
    return (f"{run.name}: {len(rows)} steps, {rate:.1f} clips/s ({which}), waiting for the loader "
            f"{100 * wait:.1f} % of the step, peak GPU memory {mem}; first step -> mean of the last 20: {curves}")


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print(summarise(Path(arg)))
