"""Two builds of the extension against each other in one process, in short alternated stretches.

The speed of this machine's cores swings from second to second (benches/JOURNAL-2026-12.md), so two
builds timed in separate runs minutes apart compare the machine as much as the builds. This
loads both ``.so`` files at once (each as the ``_loader`` of its own throw-away package, so
that neither shadows the other), then alternates them: each round builds a fresh loader of
each, in alternate order, lets it deliver ``WARM_UP_BATCHES`` batches and times the next
``--batches``, on the loader benchmark's workload (``benches/loader_vs_torch.py``).

With ``--keep``, each build keeps one loader for the whole run instead, and each round first
takes the batches it made while the other build was timed, then times the next ``--batches``:
the steady state of a long-lived loader, without a new loader's start-up (the first page faults
of its fresh buffers, for one). With ``--cached``, each build keeps one loader whose decoded
cache is filled first, and each round times whole epochs served from it for half a second. With
``--prepared``, a prepared cache (on disk) is filled once by build A, and each round builds a
fresh loader of each that reads it (no decoded cache in memory) and times it for two seconds:
a second run's speed (the entry format is the same in both builds, or B re-decodes and says so).

It prints each build's median clips/s and CPU seconds per clip, the mean minor page faults per
timed batch, and the median of the rounds' own ratios ``B / A``. For example

    cp python/compass/_loader.abi3.so /tmp/new.so   # and the other build's as /tmp/old.so
    python benches/ab_builds.py /tmp/old.so /tmp/new.so --threads 2 --rounds 30

(``python benches/loader_vs_torch.py`` writes the set first.)
"""

from __future__ import annotations

import argparse
import importlib.util
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))

import loader_vs_torch as bench  # noqa: E402

CACHED_ROUND_S = 0.5
# With --keep: the batches an idle loader holds ready (two being written, `prefetch=2` queued),
# and one more, so that the timed batches are all made while they are timed.
KEPT_DRAIN_BATCHES = 5


def load_build(so: Path, tag: str, into: Path) -> ModuleType:
    """The extension at `so`, imported as `<tag>._loader` from a copy under `into`."""
    package = into / tag
    package.mkdir()
    (package / "__init__.py").write_text("")
    target = package / "_loader.abi3.so"
    shutil.copyfile(so, target)
    spec = importlib.util.spec_from_file_location(f"{tag}._loader", target)
    if spec is None or spec.loader is None:
        raise SystemExit(f"{so}: not an extension module")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make(module: ModuleType, data: Path, threads: int, cache_bytes: int = 0, prepared: Path | None = None) -> Any:
    """The loader benchmark's configuration (`loader_vs_torch.make_rust`) from `module`."""
    ds = module.Dataset(data, modalities=["rgb", "depth", "flow"])
    extra = {} if prepared is None else {"prepared_dir": str(prepared)}
    return module.ClipLoader(
        ds, modalities=["rgb", "depth", "flow"], batch_size=bench.BATCH, num_blocks=bench.STEPS, size=bench.SIZE,
        num_threads=threads, prefetch=2, cache_bytes=cache_bytes, start_step=1, allow_overlap=True, **extra,
    )


def minor_faults() -> int:
    """This process's minor page faults so far (a fresh page's first touch is one)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def timed(source: Any, batches: int) -> tuple[float, float, float]:
    """`loader_vs_torch.timed_batches`, and the minor page faults per batch beside it."""
    faults = minor_faults()
    rate, cpu = bench.timed_batches(source, batches)
    return rate, cpu, (minor_faults() - faults) / batches


def uncached_stretch(module: ModuleType, data: Path, threads: int, batches: int) -> tuple[float, float, float]:
    source = bench.Endless(make(module, data, threads))
    for _ in range(bench.WARM_UP_BATCHES):
        source.next()
    figures = timed(source, batches)
    source.loader.close()
    return figures


def kept_stretch(source: Any, batches: int) -> tuple[float, float, float]:
    for _ in range(KEPT_DRAIN_BATCHES):
        source.next()
    return timed(source, batches)


def cached_stretch(loader: Any) -> tuple[float, float, float]:
    clips, batches, faults, cpu0, t0 = 0, 0, minor_faults(), bench.cpu_seconds(), time.perf_counter()
    while time.perf_counter() - t0 < CACHED_ROUND_S:
        for batch in loader:
            clips += batch["rgb"].shape[0]
            batches += 1
    return clips / (time.perf_counter() - t0), (bench.cpu_seconds() - cpu0) / clips, (minor_faults() - faults) / batches


def prepared_stretch(module: ModuleType, data: Path, threads: int, prepared: Path) -> tuple[float, float, float]:
    faults = minor_faults()
    rate, cpu, stats = bench.prepared_round(make(module, data, threads, prepared=prepared))
    if stats["prepared_misses"]:
        raise SystemExit(f"{stats['prepared_misses']} prepared misses: the builds' entry formats differ")
    return rate, cpu, (minor_faults() - faults) / max(stats["batches"], 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", type=Path, help="the first build's extension (.so), e.g. the baseline")
    p.add_argument("b", type=Path, help="the second build's extension (.so); ratios are B / A")
    p.add_argument("--data", type=Path, default=Path("bench-data/loader_vs_torch"), help="the loader benchmark's data")
    p.add_argument("--threads", type=int, default=2, help="loader threads")
    p.add_argument("--rounds", type=int, default=20, help="rounds; each times both builds, in alternate order")
    p.add_argument("--batches", type=int, default=5, help="batches timed per build and round (uncached)")
    p.add_argument("--keep", action="store_true", help="one loader per build for the whole run (steady state), not one per round")
    p.add_argument("--cached", action="store_true", help="time epochs served from a warm decoded cache instead")
    p.add_argument("--prepared", action="store_true", help="time fresh loaders reading a prepared cache on disk (filled first) instead")
    args = p.parse_args()
    if args.rounds < 1 or args.batches < 1 or args.threads < 1:
        p.error("--rounds, --batches and --threads must be at least 1")
    for so in (args.a, args.b):
        if not so.is_file():
            p.error(f"{so}: no such file")
    if args.keep + args.cached + args.prepared > 1:
        p.error("--keep, --cached and --prepared: pick one")
    if not args.data.is_dir():
        p.error(f"{args.data}: no data (run python benches/loader_vs_torch.py first)")

    with tempfile.TemporaryDirectory(prefix="ab_builds_") as tmp:
        builds = {"A": load_build(args.a, "ab_build_a", Path(tmp)), "B": load_build(args.b, "ab_build_b", Path(tmp))}
        cached, kept = {}, {}
        if args.keep:
            kept = {name: bench.Endless(make(module, args.data, args.threads)) for name, module in builds.items()}
        prepared = Path(tmp) / "prepared"
        if args.prepared:
            bench.fill_prepared(make(builds["A"], args.data, args.threads, prepared=prepared))
        if args.cached:
            for name, module in builds.items():
                cached[name] = make(module, args.data, args.threads, cache_bytes=4 << 30)
                list(cached[name])  # fills the cache
        rates: dict[str, list[float]] = {name: [] for name in builds}
        cpus: dict[str, list[float]] = {name: [] for name in builds}
        faults: dict[str, list[float]] = {name: [] for name in builds}
        for r in range(args.rounds):
            for name in ("A", "B") if r % 2 == 0 else ("B", "A"):
                if args.cached:
                    rate, cpu, fault = cached_stretch(cached[name])
                elif args.prepared:
                    rate, cpu, fault = prepared_stretch(builds[name], args.data, args.threads, prepared)
                elif args.keep:
                    rate, cpu, fault = kept_stretch(kept[name], args.batches)
                else:
                    rate, cpu, fault = uncached_stretch(builds[name], args.data, args.threads, args.batches)
                rates[name].append(rate)
                cpus[name].append(cpu)
                faults[name].append(fault)
        for loader in cached.values():
            loader.close()
        for source in kept.values():
            source.loader.close()
    what = "cached epochs" if args.cached else f"uncached, {args.batches} batches a stretch"
    if args.prepared:
        what = f"fresh loaders on a prepared cache, {bench.PREPARED_ROUND_S:.0f} s a stretch"
    if args.keep:
        what += ", one loader each for the run"
    print(f"{args.threads} thread(s), {what}, {args.rounds} rounds")
    for name, so in (("A", args.a), ("B", args.b)):
        print(f"{name} {so}: median {statistics.median(rates[name]):.1f} clips/s "
              f"({min(rates[name]):.1f}-{max(rates[name]):.1f}), {statistics.median(cpus[name]):.4f} CPU s per clip, "
              f"{statistics.mean(faults[name]):.0f} minor page faults per batch (mean)")
    ratios = [b / a for a, b in zip(rates["A"], rates["B"])]
    spread = ""
    if len(ratios) > 1:
        q1, _, q3 = statistics.quantiles(ratios, n=4)
        spread = f" (quartiles {q1:.3f} {q3:.3f})"
    print(f"B / A: median of the rounds' own ratios {statistics.median(ratios):.3f}{spread}")


if __name__ == "__main__":
    main()
