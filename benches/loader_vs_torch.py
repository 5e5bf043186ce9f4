"""compass._loader against a torch DataLoader that decodes with OpenCV, on the same data.

Writes (or reuses) a TartanAir-format set of 640x480 frames (RGB PNG, float32 depth and flow
.npy), then measures, interleaved over ``--rounds`` rounds, clips/s for clips of 8 time steps x
{RGB, depth, flow} resized to 128x128 in batches of 8:

- ``compass._loader`` with each thread count of ``--threads`` (default 1 and 2; up to the
  machine's cores, e.g. ``--threads 1,2,4,8,16``: the scaling line shows clips/s per count);
- ``torch.utils.data.DataLoader`` over a plain ``Dataset`` that reads with ``cv2.imread`` and
  ``np.load`` and resizes with ``cv2.resize``, with num_workers 0, 1, 2 and the largest thread
  count (the best is the peer).

Each configuration is timed over ``--batches`` batches after it has delivered
``WARM_UP_BATCHES`` (3), so that both sides are timed in their steady state. A DataLoader's
workers start together and each builds whole batches, so its batches come in groups of its worker
count: for it both counts are rounded up to whole groups (two workers: 4 and 6).

Ratios are taken within a round, then their median reported (the ratios of the medians are
printed beside them). In every round the loader's thread counts run back to back ``--repeats``
times (3), in alternate order, so that each repeat's parallel efficiency (the largest thread
count's rate over that count times the 1-thread rate) compares them under one state of the
machine: the speed of this machine's cores swings from second to second (benches/JOURNAL-2026-12.md),
and a short stretch of one count can meet a fast moment where the other met a slow one. The ratio
to the best DataLoader takes each round's median repeat against that round's DataLoader.

Also: time to first batch and the hand-over time of a ready batch (the medians of three fresh
processes), peak memory above the post-import baseline (the largest of those three), CPU seconds
per clip, and the rate of epochs served from the decoded cache (at least half a second of whole
epochs per round, with the page faults per batch). It ends with one line that scripts can read::

    RESULT ratio_vs_best_dataloader=X parallel_efficiency=X peak_extra_mb=X first_batch_s=X cached_speedup=X

Run: ``python benches/loader_vs_torch.py --rounds 5 --frames 120`` (about three minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

SIZE = (128, 128)
STEPS = 8
BATCH = 8
CACHED_ROUND_S = 0.5  # seconds of cached epochs timed per round
PREPARED_ROUND_S = 2.0  # seconds of a fresh loader on the prepared cache timed per round
FRESH_PROCESSES = 3  # fresh processes timed to their first batch (the median is reported)
# Batches each configuration delivers before it is timed, so that a short timed stretch sees the
# steady state, not a pipeline filled during start-up (a DataLoader's workers all start at once;
# the loader queues its second batch only once its first is out). A DataLoader with workers
# rounds this and --batches up to whole groups of its workers' batches (see main).
WARM_UP_BATCHES = 3
W, H = 640, 480


# ----------------------------------------------------------------------------- data


def synth_frame(i: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A frame that compresses like a rendered one: gradients, blocks, mild noise."""
    rng = np.random.default_rng(seed * 100_003 + i)
    yy, xx = np.mgrid[0:H, 0:W]
    block = (((xx // 40) + (yy // 30) + i + seed) % 5) * 30
    rgb = np.stack([(xx * (c + 1) // 5 + yy // 3 + block) for c in range(3)], axis=-1)
    rgb = np.clip(rgb + rng.integers(-4, 5, rgb.shape), 0, 255).astype(np.uint8)
    depth = (1.0 + xx * 0.01 + yy * 0.02 + i).astype(np.float32)
    depth[:60] = 10000.0  # sky
    flow = np.stack([np.full((H, W), 1.5 + 0.01 * i), (yy - H / 2) * 0.01], axis=-1).astype(np.float32)
    return rgb, depth, flow


def write_dataset(root: Path, frames: int, photos: list[Path] | None = None) -> Path:
    """The benchmark's set. With `photos` (camera PNGs of 640x480), the RGB frames are their
    bytes, cycled: photographs compress and decode unlike rendered frames (TartanAir's are
    written at zlib's fastest level with mostly Paeth and Up rows)."""
    marker = root / f".complete-{frames}{'-photos' if photos else ''}"
    if marker.exists():
        return root
    if root.exists():  # another --frames (or an interrupted write): start again, not on top of it
        shutil.rmtree(root)
    per_traj = frames // 2
    for t in range(2):
        d = root / "bench" / "Easy" / f"P{t:03d}"
        for sub in ("image_left", "depth_left", "flow"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        lines = []
        for i in range(per_traj):
            rgb, depth, flow = synth_frame(i, t)
            if photos:
                shutil.copyfile(photos[(t * per_traj + i) % len(photos)], d / f"image_left/{i:06d}_left.png")
            else:
                cv2.imwrite(str(d / f"image_left/{i:06d}_left.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            np.save(d / f"depth_left/{i:06d}_left_depth.npy", depth)
            if i + 1 < per_traj:
                np.save(d / f"flow/{i:06d}_{i + 1:06d}_flow.npy", flow)
            lines.append(f"{i * 0.1} 0 0 0 0 0 1")
        (d / "pose_left.txt").write_text("\n".join(lines) + "\n")
    marker.write_text("ok")
    return root


# ----------------------------------------------------------------------------- peers


def clip_starts(root: Path) -> list[tuple[Path, int]]:
    """A clip at every start frame of every trajectory (as the Rust loader with start_step=1)."""
    out = []
    for traj in sorted((root / "bench" / "Easy").iterdir()):
        n = len(list((traj / "flow").iterdir()))  # frames with a flow to the next frame
        out.extend((traj, s) for s in range(0, n - STEPS + 1))
    return out


class OpenCVClips:
    """A plain torch Dataset: one clip per item, decoded with OpenCV and numpy."""

    def __init__(self, root: Path) -> None:
        self.items = clip_starts(root)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        import torch

        traj, start = self.items[index]
        rgb = np.empty((STEPS, 3, 1, *SIZE), np.uint8)
        depth = np.empty((STEPS, 1, 1, *SIZE), np.float32)
        flow = np.empty((STEPS, 2, 1, *SIZE), np.float32)
        for n in range(STEPS):
            f = start + n
            img = cv2.imread(str(traj / f"image_left/{f:06d}_left.png"), cv2.IMREAD_COLOR)
            img = cv2.cvtColor(cv2.resize(img, SIZE[::-1], interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
            rgb[n, :, 0] = img.transpose(2, 0, 1)
            d = np.load(traj / f"depth_left/{f:06d}_left_depth.npy")
            depth[n, 0, 0] = cv2.resize(d, SIZE[::-1], interpolation=cv2.INTER_NEAREST)
            fl = np.load(traj / f"flow/{f:06d}_{f + 1:06d}_flow.npy")
            fl = cv2.resize(fl, SIZE[::-1], interpolation=cv2.INTER_AREA)
            fl[..., 0] *= SIZE[1] / W
            fl[..., 1] *= SIZE[0] / H
            flow[n, :, 0] = fl.transpose(2, 0, 1)
        return {"rgb": torch.from_numpy(rgb), "depth": torch.from_numpy(depth), "flow": torch.from_numpy(flow)}


def make_dataloader(root: Path, workers: int) -> Any:
    import torch.utils.data as tud

    return tud.DataLoader(
        OpenCVClips(root),
        batch_size=BATCH,
        shuffle=True,
        num_workers=workers,
        drop_last=True,
        persistent_workers=workers > 0,
        prefetch_factor=2 if workers > 0 else None,
    )


def make_rust(root: Path, threads: int, cache_bytes: int = 0, prepared: Path | None = None) -> Any:
    from compass import _loader

    ds = _loader.Dataset(root, modalities=["rgb", "depth", "flow"])
    return _loader.ClipLoader(
        ds, modalities=["rgb", "depth", "flow"], batch_size=BATCH, num_blocks=STEPS, size=SIZE,
        num_threads=threads, prefetch=2, cache_bytes=cache_bytes,
        prepared_dir=None if prepared is None else str(prepared),
        # A clip at every start, as the DataLoader peer: the decode work per clip is the same.
        start_step=1, allow_overlap=True,
    )


class Endless:
    """Batches from an iterable, restarting it at the end of each epoch."""

    def __init__(self, loader: Any) -> None:
        self.loader = loader
        self.it = iter(loader)

    def next(self) -> Any:
        try:
            return next(self.it)
        except StopIteration:
            self.it = iter(self.loader)
            return next(self.it)


def cpu_seconds() -> float:
    self_ = resource.getrusage(resource.RUSAGE_SELF)
    try:
        import psutil

        kids = sum(c.cpu_times().user + c.cpu_times().system for c in psutil.Process().children(recursive=True))
    except Exception:
        kids = 0.0
    return self_.ru_utime + self_.ru_stime + kids


def timed_batches(source: Endless, batches: int) -> tuple[float, float]:
    """(clips/s, CPU seconds per clip) over `batches` batches."""
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    for _ in range(batches):
        source.next()
    dt, dcpu = time.perf_counter() - t0, cpu_seconds() - cpu0
    clips = batches * BATCH
    return clips / dt, dcpu / clips


def timed_for(source: Endless, seconds: float) -> tuple[float, float]:
    """(clips/s, CPU seconds per clip) over whole batches for about `seconds`."""
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    clips = 0
    while time.perf_counter() - t0 < seconds:
        clips += source.next()["rgb"].shape[0]
    dt, dcpu = time.perf_counter() - t0, cpu_seconds() - cpu0
    return clips / dt, dcpu / clips


def fill_prepared(loader: Any) -> None:
    """Writes every frame of `loader`'s dataset to its prepared cache (as ``python -m
    compass.data.prepare`` does), then closes it."""
    loader.prepare(0, loader.frame_count())
    loader.close()


def prepared_round(loader: Any) -> tuple[float, float, dict[str, Any]]:
    """A fresh loader on a filled prepared cache: (clips/s, CPU seconds per clip, its stats),
    timed over seconds as the in-memory cache is (at over 2,000 clips/s the default few batches
    would be a few milliseconds of a thread pool's start); the loader is closed after."""
    source = Endless(loader)
    for _ in range(WARM_UP_BATCHES):
        source.next()
    rate, cpu = timed_for(source, PREPARED_ROUND_S)
    stats = loader.stats()
    loader.close()
    return rate, cpu, stats


# ----------------------------------------------------------------------------- memory / first batch


def child_measure(kind: str, root: Path, batches: int) -> dict[str, float]:
    """Run in a fresh process: peak RSS (process tree) above the post-import baseline."""
    import psutil
    import torch  # noqa: F401  (the baseline includes torch, as in training)

    from compass import _loader  # noqa: F401

    proc = psutil.Process()

    def tree_rss() -> int:
        total = proc.memory_info().rss
        for c in proc.children(recursive=True):
            try:
                total += c.memory_info().rss
            except psutil.Error:
                pass
        return total

    baseline = tree_rss()
    peak = [baseline]
    done = threading.Event()
    # Time to first batch, with nothing else running (the sampler below costs CPU).
    t0 = time.perf_counter()
    if kind.startswith("rust"):
        loader = make_rust(root, int(kind[-1]))
    else:
        loader = make_dataloader(root, int(kind[-1]))
    it = Endless(loader)
    it.next()
    first = time.perf_counter() - t0
    handoff = float("nan")
    if kind.startswith("rust"):
        time.sleep(1.0)  # let the prefetch queue fill, then time the hand-over of a ready batch
        h0 = time.perf_counter()
        it.next()
        handoff = time.perf_counter() - h0

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], tree_rss())
            time.sleep(0.005)

    peak[0] = max(peak[0], tree_rss())
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    for _ in range(batches):
        it.next()
    done.set()
    sampler.join()
    batch_bytes = BATCH * STEPS * SIZE[0] * SIZE[1] * (3 * 1 + 1 * 4 + 2 * 4)
    return {
        "first_batch_s": first,
        "handoff_ms": handoff * 1e3,
        "peak_extra_mb": (peak[0] - baseline) / 2**20,
        "batch_mb": batch_bytes / 2**20,
    }


def measure_in_child(kind: str, root: Path, batches: int) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--child", kind, "--data", str(root), "--child-batches", str(batches)],
        capture_output=True, text=True, check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def fresh_processes(kind: str, root: Path, batches: int) -> dict[str, Any]:
    """`measure_in_child` in FRESH_PROCESSES processes: the median first batch (each run's too)
    and hand-over, the largest peak memory."""
    runs = [measure_in_child(kind, root, batches) for _ in range(FRESH_PROCESSES)]
    firsts = [r["first_batch_s"] for r in runs]
    return {
        "first_batch_s": statistics.median(firsts),
        "first_batch_runs_s": firsts,
        "handoff_ms": statistics.median(r["handoff_ms"] for r in runs),
        "peak_extra_mb": max(r["peak_extra_mb"] for r in runs),
        "batch_mb": runs[0]["batch_mb"],
    }


def paired(num: list[float], den: list[float], scale: float = 1.0) -> list[float]:
    """The ratios num[i] / (scale x den[i]) of stretches timed close together (one round, or one
    repeat of the loader's thread counts).

    The machine's speed drifts by 10-20 % over a run (a shared VM). A ratio of two medians can
    pair one configuration's fast stretches with the other's slow ones (for one loader, on one
    machine, it gave parallel efficiencies from 0.85 to 1.02), where a ratio of stretches timed
    seconds apart compares the two under one state of the machine.
    """
    return [a / (scale * b) for a, b in zip(num, den)]


# ----------------------------------------------------------------------------- main


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (the median is reported); at least 5 for RESULTS.md")
    parser.add_argument("--frames", type=int, default=120,
                        help="frames in the generated set (3.7 MB of .npy each); more frames, longer epochs")
    parser.add_argument("--batches", type=int, default=5,
                        help="batches timed per configuration and round (for a DataLoader with workers, rounded up to whole "
                        "groups of its workers' batches)")
    parser.add_argument("--data", type=Path, default=Path("bench-data/loader_vs_torch"),
                        help="where the set is written (reused if complete)")
    parser.add_argument("--json", type=Path, default=None, help="also write all figures to this JSON file")
    parser.add_argument("--photos", type=Path, default=None,
                        help="a folder of 640x480 camera PNGs (e.g. real TartanAir frames) to use as the RGB frames, cycled, "
                        "instead of generated ones (then the set goes to --data with '-photos' appended)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="times the loader's thread counts are timed in each round, back to back in alternate order "
                        "(the parallel efficiency is the median of the rounds x repeats ratios)")
    parser.add_argument("--threads", default="1,2",
                        help="loader thread counts to time, comma-separated, e.g. 1,2,4,8,16 (each at most the machine's "
                        "cores); the largest is compared with the DataLoader, and each with its count times the 1-thread rate")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child-batches", type=int, default=4, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.child:
        print(json.dumps(child_measure(args.child, args.data, args.child_batches)))
        return

    t0 = time.perf_counter()
    photos = sorted(args.photos.glob("*.png")) if args.photos else None
    if args.photos and not photos:
        parser.error(f"--photos {args.photos}: no PNG there")
    data = args.data.with_name(args.data.name + "-photos") if photos else args.data
    root = write_dataset(data, args.frames, photos)
    kind = f"RGB: {len(photos)} camera PNGs from {args.photos}, cycled" if photos else "RGB: generated (flat-shaded) frames"
    print(f"data: {root} ({args.frames} frames of {W}x{H}; {kind}; written/checked in {time.perf_counter() - t0:.1f} s)")
    from compass import _loader

    ds = _loader.Dataset(root)
    print(f"index: {len(ds)} trajectories, {ds.num_frames} frames in {ds.index_seconds * 1e3:.2f} ms")

    try:
        counts = sorted({int(t) for t in args.threads.split(",") if t.strip()} | {1})
    except ValueError:
        parser.error(f"--threads must be comma-separated integers, got {args.threads!r}")
    if args.rounds < 1 or args.repeats < 1 or args.batches < 1:
        parser.error("--rounds, --repeats and --batches must be at least 1")
    cores = os.cpu_count() or 1
    if counts[0] < 1 or counts[-1] > cores:
        parser.error(f"--threads must be between 1 and the machine's {cores} cores, got {args.threads!r}")

    def label(n: int) -> str:
        return f"compass {n} thread{'s' if n > 1 else ''}"

    top = label(counts[-1])
    configs: dict[str, Callable[[], Any]] = {label(n): (lambda n=n: make_rust(root, n)) for n in counts}  # type: ignore[misc]
    # Batches delivered before timing, and batches timed, per configuration.
    warm_up = {label(n): WARM_UP_BATCHES for n in counts}
    timed = {label(n): args.batches for n in counts}
    # DataLoader peers: no worker, 1, 2, and as many workers as the most loader threads.
    for w in sorted({0, 1, min(2, cores), counts[-1]}):
        name = f"DataLoader workers={w}"
        configs[name] = lambda w=w: make_dataloader(root, w)  # type: ignore[misc]
        # Its workers start together and each builds whole batches, so its batches come in
        # groups of `w`: both counts are whole groups, or a stretch that starts or ends inside
        # a group times a part of a group's work (five batches after one: about 15 % too fast).
        group = max(w, 1)
        warm_up[name] = -(-WARM_UP_BATCHES // group) * group
        timed[name] = -(-args.batches // group) * group
    # A stretch that runs past the end of an epoch times the restart too (a DataLoader refills
    # all its workers): say so, and how many frames would avoid it.
    per_epoch = len(clip_starts(root)) // BATCH
    longest = max(warm_up[c] + timed[c] for c in configs)
    if longest > per_epoch:
        print(f"note: {longest} batches per configuration and round, {per_epoch} in an epoch of --frames "
              f"{args.frames}: the rates include an epoch's restart (--frames {2 * (longest * BATCH // 2 + STEPS)} avoids it)")
    rates: dict[str, list[float]] = {name: [] for name in configs}
    cpus: dict[str, list[float]] = {name: [] for name in configs}
    compass_names = [label(n) for n in counts]
    others = [n for n in configs if n not in compass_names]
    for r in range(args.rounds):
        # The loader's thread counts run back to back, --repeats times, in alternate order, so
        # that each repeat's own ratio of them sees one state of the machine (see `paired`).
        order = [name for k in range(args.repeats)
                 for name in (compass_names if (r * args.repeats + k) % 2 == 0 else compass_names[::-1])] + others
        for name in order:
            make = configs[name]
            # One configuration runs at a time: nothing else prefetches in the background.
            loader = make()
            source = Endless(loader)
            for _ in range(warm_up[name]):  # thread or worker start, first batches
                source.next()
            rate, cpu = timed_batches(source, timed[name])
            rates[name].append(rate)
            cpus[name].append(cpu)
            if hasattr(loader, "close"):
                loader.close()
            del source, loader
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(
            f"{n} {' '.join(f'{x:.1f}' for x in rates[n][-(args.repeats if n in compass_names else 1):])}" for n in configs), flush=True)

    # Cached epochs: warm the cache with one epoch, then time epochs served from it. An epoch
    # from the cache takes tens of milliseconds, short enough for a neighbour's burst on a
    # shared machine to slow every epoch of a round, so each round times whole epochs for at
    # least CACHED_ROUND_S, and counts the minor page faults (fresh memory under a batch).
    cached = make_rust(root, counts[-1], cache_bytes=4 << 30)
    list(cached)
    cached_rates, faults_per_batch = [], []
    for _ in range(max(args.rounds, 3)):
        n = batches = 0
        faults0, t = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
        while time.perf_counter() - t < CACHED_ROUND_S:
            for b in cached:
                n += b["rgb"].shape[0]
                batches += 1
        cached_rates.append(n / (time.perf_counter() - t))
        faults_per_batch.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0) / batches)
    stats = cached.stats()
    del cached

    # The prepared cache: filled once (as `python -m compass.data.prepare` does), then each
    # round a fresh loader reads it (no decoded-frame cache in memory): a second run's speed.
    with tempfile.TemporaryDirectory() as prep_dir:
        fill_prepared(make_rust(root, counts[-1], prepared=Path(prep_dir)))
        prepared_rates, prepared_cpus = [], []
        for _ in range(args.rounds):
            rate, cpu, prepared_stats = prepared_round(make_rust(root, counts[-1], prepared=Path(prep_dir)))
            prepared_rates.append(rate)
            prepared_cpus.append(cpu)

    best_dl = max((n for n in configs if n.startswith("DataLoader")), key=lambda n: statistics.median(rates[n]))
    mem_rust = fresh_processes(f"rust{min(counts[-1], 2)}", root, args.batches)
    mem_dl = fresh_processes(f"dataloader{min(int(best_dl.split('=')[1]), 2)}", root, args.batches)

    med = {n: statistics.median(v) for n, v in rates.items()}
    print()
    print(f"{'configuration':<24} {'clips/s (median)':>17} {'min':>7} {'max':>7} {'CPU s/clip':>11}")
    for n in configs:
        print(f"{n:<24} {med[n]:>17.1f} {min(rates[n]):>7.1f} {max(rates[n]):>7.1f} {statistics.median(cpus[n]):>11.4f}")
    cached_rate = statistics.median(cached_rates)
    print(f"{top + ' cached':<24} {cached_rate:>17.1f} {min(cached_rates):>7.1f} {max(cached_rates):>7.1f}"
          f"   (cache {stats['cache_bytes'] / 2**20:.0f} MB, {stats['cache_hits']} hits; page faults per batch, by round: "
          + " ".join(f"{f:.0f}" for f in faults_per_batch) + ")")
    # Per round: the median of the loader's repeats against that round's DataLoader.
    top_by_round = [statistics.median(rates[top][r * args.repeats:(r + 1) * args.repeats]) for r in range(args.rounds)]
    ratio_rounds = paired(top_by_round, rates[best_dl])
    efficiency_repeats = paired(rates[top], rates[label(1)], counts[-1])
    ratio, efficiency = statistics.median(ratio_rounds), statistics.median(efficiency_repeats)
    bound = (2 + 2) * mem_rust["batch_mb"] + 64
    print()
    print("scaling: " + ", ".join(f"{n} thread(s) {med[label(n)]:.1f} clips/s "
                                  f"(efficiency {statistics.median(paired(rates[label(n)], rates[label(1)], n)):.2f})"
                                  for n in counts))
    print(f"best DataLoader: {best_dl}; {top} / best = {ratio:.2f}x (median of the rounds' own ratios: "
          + " ".join(f"{x:.2f}" for x in ratio_rounds) + f"; ratio of the medians {med[top] / med[best_dl]:.2f}x)")
    print(f"parallel efficiency ({counts[-1]} threads / {counts[-1]} x 1 thread) = {efficiency:.3f} (median of the repeats' own: "
          + " ".join(f"{x:.2f}" for x in efficiency_repeats)
          + f"; ratio of the medians {med[top] / (counts[-1] * med[label(1)]):.2f})")
    print(f"first batch (median of {FRESH_PROCESSES} fresh processes): compass {mem_rust['first_batch_s']:.3f} s "
          f"({' '.join(f'{x:.3f}' for x in mem_rust['first_batch_runs_s'])}), {best_dl} {mem_dl['first_batch_s']:.3f} s")
    print(f"hand-over of a ready batch: {mem_rust['handoff_ms']:.3f} ms")
    print(f"peak memory above baseline: compass {mem_rust['peak_extra_mb']:.0f} MB (bound {bound:.0f} MB for prefetch 2, "
          f"batch {mem_rust['batch_mb']:.1f} MB), {best_dl} {mem_dl['peak_extra_mb']:.0f} MB")
    print(f"cached epoch: {cached_rate / med[top]:.1f}x the uncached {counts[-1]}-thread rate")
    prepared_rate = statistics.median(prepared_rates)
    print(f"prepared cache (a fresh loader, frames read from disk): {prepared_rate:.1f} clips/s "
          f"({' '.join(f'{x:.1f}' for x in prepared_rates)}), {statistics.median(prepared_cpus):.4f} CPU s/clip, "
          f"{prepared_rate / med[top]:.1f}x the uncached rate; last round: {prepared_stats['prepared_hits']} hits, "
          f"{prepared_stats['prepared_misses']} misses")
    print(f"per core: {1 / statistics.median(cpus[top]):.1f} clips per CPU second uncached, "
          f"{1 / statistics.median(prepared_cpus):.1f} from the prepared cache")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    result = {
        "ratio_vs_best_dataloader": ratio,
        "parallel_efficiency": efficiency,
        "peak_extra_mb": mem_rust["peak_extra_mb"],
        "first_batch_s": mem_rust["first_batch_s"],
        "cached_speedup": cached_rate / med[top],
        "prepared_speedup": prepared_rate / med[top],
        "cpu_s_per_clip": statistics.median(cpus[top]),
    }
    if args.json:
        args.json.write_text(json.dumps({"median_clips_per_s": med, "rates": rates, "ratio_rounds": ratio_rounds,
                                         "efficiency_repeats": efficiency_repeats, "memory": [mem_rust, mem_dl], **result}, indent=2))
    print("RESULT " + " ".join(f"{k}={v:.3f}" for k, v in result.items()))


if __name__ == "__main__":
    main()
