"""The loader's parallel efficiency pooled over several runs of ``benches/loader_vs_torch.py``: the
back-to-back repeats of every run together, where each run reports only the median of its own.

    for i in 1 2 3; do python benches/loader_vs_torch.py --rounds 5 --frames 120 --json run$i.json; done
    python benches/tools/pooled_efficiency.py run*.json --bar 0.92
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", type=Path, nargs="+", help="JSON files written by loader_vs_torch.py --json")
    p.add_argument("--bar", type=float, default=0.92, help="count the repeats and runs under this (default 0.92)")
    args = p.parse_args()
    repeats: list[float] = []
    for path in args.runs:
        try:
            run = json.loads(path.read_text())
            mine = [float(x) for x in run["efficiency_repeats"]]
            print(f"{path}: efficiency {run['parallel_efficiency']:.3f} (median of {len(mine)} repeats)")
        except (OSError, ValueError, KeyError, TypeError) as e:
            p.error(f"{path}: not a loader_vs_torch.py --json file ({e})")
        repeats += mine
    if len(repeats) < 2:
        p.error("need at least two repeats in all")
    q1, median, q3 = statistics.quantiles(repeats, n=4)
    under = sum(x < args.bar for x in repeats)
    print(f"{len(repeats)} repeats of {len(args.runs)} runs: median {median:.3f}, quartiles {q1:.2f}-{q3:.2f}, "
          f"extremes {min(repeats):.2f} and {max(repeats):.2f}, {under} under {args.bar}")


if __name__ == "__main__":
    main()
