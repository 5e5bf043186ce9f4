"""Summarises pretraining runs from their ``OUT/metrics.csv``: steps, the median clips/s after
the first 10 steps (warm-up and compilation excluded), the mean share of the step spent waiting
for the loader, the peak GPU memory (CUDA runs), and each loss and accuracy at the first step and
as the mean of the last 20. benches/gpu_check.sh calls it; benches/JOURNAL-2026-12.md's pretraining
figures come from it.

    python benches/summarise_run.py runs/paper-default runs/legacy-default
    python benches/summarise_run.py --feed loader.txt RUN...   # the loader cores those steps need

``--feed`` reads the output of ``benches/loader_vs_torch.py`` (its ``per core:`` line) and says
only how many loader cores the fastest of the runs' steps needs, decoding and from a prepared
cache (the runs' own lines come from a call without it).
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import statistics
from pathlib import Path


def steady_rows(rows: list[dict[str, str]]) -> tuple[list[dict[str, str]], str]:
    """The steps after the first 10 (all of them in a shorter run), and how the median says it."""
    return (rows[10:], "median after step 10") if len(rows) > 10 else (rows, "median")


def median_rate(rows: list[dict[str, str]]) -> float:
    """The median clips/s of `rows`."""
    return statistics.median(float(r["clips_per_s"]) for r in rows)


def summarise(run: Path) -> str:
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    if not rows:
        return f"{run}: no steps logged"
    steady, which = steady_rows(rows)
    rate = median_rate(steady)
    wait = statistics.mean(float(r["wait_share"]) for r in steady)
    gpu = [float(r["gpu_mem_gib"]) for r in rows if r.get("gpu_mem_gib")]
    mem = f"{max(gpu):.2f} GiB" if gpu else "n/a (not a CUDA run)"
    last = rows[-20:]
    curves = ", ".join(f"{k} {float(rows[0][k]):.3f} -> {statistics.mean(float(r[k]) for r in last):.3f}"
                       for k in rows[0] if k.startswith(("loss", "acc")))
    return (f"{run.name}: {len(rows)} steps, {rate:.1f} clips/s ({which}), waiting for the loader "
            f"{100 * wait:.1f} % of the step, peak GPU memory {mem}; first step -> mean of the last 20: {curves}")


def feed(loader_output: Path, runs: list[Path]) -> str:
    """The loader cores that the fastest of `runs`' steps needs, from the loader benchmark's
    per-core figures in `loader_output`."""
    text = loader_output.read_text()
    found = re.search(r"per core: ([0-9.]+) clips per CPU second uncached, ([0-9.]+) from the prepared cache", text)
    if found is None:
        raise SystemExit(f"{loader_output}: no 'per core:' line (the output of benches/loader_vs_torch.py?)")
    uncached, prepared = float(found[1]), float(found[2])
    rates = {r.name: median_rate(steady_rows(rows)[0]) for r in runs
             if (rows := list(csv.DictReader((r / "metrics.csv").open())))}
    if not rates:
        return "no steps logged: nothing to feed"
    name = max(rates, key=lambda k: rates[k])
    return (f"fastest step: {rates[name]:.1f} clips/s ({name}); the loader gives {uncached:.1f} clips per core-second "
            f"decoding, {prepared:.1f} from a prepared cache: about {math.ceil(rates[name] / uncached)} loader cores "
            f"decoding, {math.ceil(rates[name] / prepared)} reading a prepared cache")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", type=Path, nargs="+", help="pretraining run folders (each with a metrics.csv)")
    p.add_argument("--feed", type=Path, default=None,
                   help="the output of benches/loader_vs_torch.py: say (only) how many loader cores the fastest step needs")
    args = p.parse_args()
    if args.feed is not None:
        print(feed(args.feed, args.runs))
        return
    for run in args.runs:
        print(summarise(run))


if __name__ == "__main__":
    main()
