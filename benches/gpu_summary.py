"""Summarises pretraining runs for benches/gpu_check.sh: for each OUT/metrics.csv given, the
median clips/s after the first 10 steps (compilation and warm-up excluded), the mean share of
step time spent waiting for the loader, and the peak GPU memory.

    python benches/gpu_summary.py runs/gpu_check/bf16 runs/gpu_check/bf16_compile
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
    mem = max((float(r["gpu_mem_gib"]) for r in rows if r.get("gpu_mem_gib")), default=float("nan"))
    return (f"{run.name}: {len(rows)} steps, {rate:.1f} clips/s ({which}), waiting for the loader "
            f"{100 * wait:.1f} % of the step, peak GPU memory {mem:.2f} GiB, final loss {float(rows[-1]['loss']):.3f}")


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print(summarise(Path(arg)))
