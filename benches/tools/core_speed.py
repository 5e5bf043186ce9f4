"""How steady this machine's cores are: a fixed pure-Python integer loop timed in one process
alone, then in two processes at once, ``--times`` times in turn. No memory traffic, no I/O: what
varies is the core itself (on a shared VM, another tenant on the host's sibling hyperthread).

    python benches/tools/core_speed.py --times 6

Read a parallel efficiency (``benches/loader_vs_torch.py``) against it: if one process's time
swings from run to run, short timed stretches of the loader swing as much, and if two processes
at once each take longer than one alone, no program scales to 2x on this machine.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time


def work(steps: int) -> float:
    """Seconds for `steps` multiply-adds in the interpreter."""
    t = time.perf_counter()
    x = 0
    for i in range(steps):
        x += i * i
    return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--times", type=int, default=6, help="alone / both-at-once pairs (default 6)")
    p.add_argument("--steps", type=int, default=15_000_000, help="loop steps per process (default 15 million, ~1.5 s)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(f"{work(args.steps):.3f}")
        return
    cmd = [sys.executable, __file__, "--child", "--steps", str(args.steps)]
    for i in range(args.times):
        alone = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip()
        pair = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for _ in range(2)]
        both = [proc.communicate()[0].strip() for proc in pair]
        print(f"{i + 1}: alone {alone} s, two at once {' '.join(both)} s", flush=True)


if __name__ == "__main__":
    main()
