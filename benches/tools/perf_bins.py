"""Which thread ran on which CPU, in short time bins: a timeline of a ``perf record --sample-cpu``
profile. For example, cached epochs of the loader benchmark's set:

    perf record --sample-cpu -F 10000 -o cached.data python benches/tools/cache_epochs.py --epochs 60
    perf script -i cached.data -F comm,tid,cpu,time | python benches/tools/perf_bins.py --at 0.6 --bins 48

Each line is one bin: per CPU, the threads sampled there (renumbered t0, t1, ... in order of
appearance) and their samples. A CPU fully busy for a bin gets frequency x bin samples (10 kHz
and 0.25 ms: 2.5); two threads listed under one CPU in one bin took turns on it. The last line
gives the samples per millisecond over the window, against the most the CPUs could give.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import Counter, defaultdict

# `perf script -F comm,tid,cpu,time`: "compass-loader- 27239 [000] 27624.887898:"
LINE = re.compile(r"^\s*(?P<comm>.+?)\s+(?P<tid>\d+)\s+\[(?P<cpu>\d+)\]\s+(?P<time>\d+\.\d+):")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--at", type=float, default=0.6, help="where the window starts, as a fraction of the profile's span (default 0.6)")
    p.add_argument("--bins", type=int, default=48, help="bins printed (default 48)")
    p.add_argument("--bin-ms", type=float, default=0.25, help="bin width in milliseconds (default 0.25)")
    p.add_argument("--freq", type=float, default=10000, help="the -F of perf record, in Hz (default 10000)")
    args = p.parse_args()
    samples = []
    for line in sys.stdin:
        m = LINE.match(line)
        if m:
            samples.append((float(m["time"]), int(m["cpu"]), m["tid"], m["comm"]))
    if not samples:
        p.error("no samples on standard input: pipe in `perf script -F comm,tid,cpu,time`")
    first, last = samples[0][0], samples[-1][0]
    start = first + (last - first) * args.at
    width = args.bin_ms / 1e3
    bins: dict[int, Counter[tuple[int, str]]] = defaultdict(Counter)
    names: dict[str, str] = {}
    cpus = sorted({s[1] for s in samples})
    for t, cpu, tid, comm in samples:
        b = int((t - start) / width)
        if 0 <= b < args.bins:
            label = names.setdefault(tid, f"t{len(names)}")
            bins[b][(cpu, f"{label}({comm.strip()})")] += 1
    for b in range(args.bins):
        per_cpu = [
            f"cpu{cpu}: " + (" ".join(f"{name}x{n}" for (c, name), n in sorted(bins[b].items()) if c == cpu) or "-")
            for cpu in cpus
        ]
        print(f"{b * args.bin_ms:7.2f} ms  " + "  |  ".join(per_cpu))
    total = sum(sum(c.values()) for c in bins.values())
    window_ms = args.bins * args.bin_ms
    print(f"samples per ms over {window_ms:.1f} ms: {total / window_ms:.1f} "
          f"(at most {len(cpus) * args.freq / 1e3:.0f} with every one of {len(cpus)} CPUs busy)")


if __name__ == "__main__":
    main()
