"""What the loader benchmark's warm-up and timed counts do to a configuration's measured rate:
clips/s of one configuration for each (batches delivered before timing, batches timed) pair.
The reason ``benches/loader_vs_torch.py`` warms every configuration up for three batches and
counts a DataLoader's batches in whole groups of its workers (its workers start together, so
its batches come in groups). For example

    python benches/tools/warm_up.py --kind dataloader --workers 2 --pairs 1/5,3/5,4/5,2/6,4/6,4/12

(``python benches/loader_vs_torch.py`` writes the set first.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import add_data_flag, loader_benchmark  # noqa: E402

bench = loader_benchmark()  # its numpy import is any training process's, not the loader's


def rate(kind: str, root: Path, workers: int, warm: int, timed: int) -> float:
    """Clips/s of a fresh loader of `kind` over `timed` batches after `warm` batches."""
    loader = bench.make_rust(root, workers) if kind == "compass" else bench.make_dataloader(root, workers)
    source = bench.Endless(loader)
    for _ in range(warm):
        source.next()
    clips_per_s, _ = bench.timed_batches(source, timed)
    if hasattr(loader, "close"):
        loader.close()
    return clips_per_s


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_flag(p)
    p.add_argument("--kind", choices=["compass", "dataloader"], default="dataloader", help="which side to time")
    p.add_argument("--workers", type=int, default=2, help="DataLoader workers, or compass loader threads")
    p.add_argument("--pairs", default="1/5,3/5,4/5,2/6,4/6,4/12", help="warm-up/timed batch counts, comma-separated")
    p.add_argument("--repeats", type=int, default=2, help="times the whole list is run (a line each)")
    args = p.parse_args()
    try:
        pairs = [tuple(int(x) for x in pair.split("/")) for pair in args.pairs.split(",")]
    except ValueError:
        p.error(f"--pairs must look like 1/5,4/6, got {args.pairs!r}")
    for _ in range(args.repeats):
        line = [f"{w}/{t}: {rate(args.kind, args.data, args.workers, w, t):.1f}" for w, t in pairs]
        print(f"{args.kind} {args.workers}: " + "  ".join(line), flush=True)


if __name__ == "__main__":
    main()
