"""``python -m compass.data.verify ROOT``: checks a dataset before a long run, in one pass.

For every trajectory (TartanAir, KITTI or a manifest) it reports every problem it finds, not
the first: whether the loader can index it (pose lines, frame counts, calibration); every file
of every stream, decoded whole (a truncated PNG is found here, not an hour into training), its
dtype and channels for the stream, one size per stream; with data checks (the default) also NaN
or inf in depth and flow and flow-mask values other than TartanAir's. A TartanAir trajectory
whose streams disagree (a missing file, a stream cut short) is walked folder by folder, so the
missing files are named beside whatever else is wrong with it.

Per trajectory it also lists the streams it has, those the loader can derive (flow from depth
and poses), and the presets of ``python -m compass.pretrain`` that can train on it.

It prints a line per trajectory and a summary, or a JSON report with ``--json``; it exits 0 when
all is well, 1 when it found problems and 2 for a usage error (no such folder, no dataset
layout). A damaged trajectory can then be left out of training: ``Dataset(root,
exclude=report["damaged"])``, or ``--on-error skip`` in ``python -m compass.pretrain``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from compass import _loader
from compass.data.flow import available_streams
from compass.errors import LoaderError
from compass.methods import METHODS
from compass.utils.cli import Parser, fail

__all__ = ["TrajectoryReport", "downstream_tasks", "main", "trainable_presets", "verify"]

# What each stream kind must decode to: allowed dtypes and channel counts.
EXPECTED: dict[str, tuple[set[str], set[int]]] = {
    "image": ({"uint8", "uint16"}, {3, 4}),
    "gray": ({"uint8", "uint16"}, {1}),
    "depth": ({"float32", "uint16"}, {1}),
    "flow": ({"float32"}, {2, 3}),
    "mask": ({"uint8"}, {1}),
    "seg": ({"uint8", "uint16"}, {1}),
}
# TartanAir's flow-mask values: valid, cross-occlusion, self-occlusion, out of view (and 200,
# out of the 16-bit packing's range).
MASK_VALUES = {0, 1, 10, 100, 200}
MAX_PROBLEMS = 20  # per trajectory, so one broken folder does not flood the report
Tick = Callable[[], None]


@dataclass
class TrajectoryReport:
    """What one trajectory holds and what is wrong with it (nothing, if ``problems`` is empty)."""

    id: str
    frames: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    more: int = 0  # problems beyond the first MAX_PROBLEMS
    derivable: list[str] = field(default_factory=list)  # streams the loader can compute (flow_source)
    presets: list[str] = field(default_factory=list)  # pretraining presets that can train on it
    tasks: list[str] = field(default_factory=list)  # downstream uses it can serve (downstream_tasks)
    posed: bool = False

    def add(self, problem: str) -> None:
        if len(self.problems) < MAX_PROBLEMS:
            self.problems.append(problem)
        else:
            self.more += 1

    @property
    def ok(self) -> bool:
        return not self.problems and not self.more


def trainable_presets(available: set[str]) -> list[str]:
    """The presets of ``python -m compass.pretrain`` whose streams are all in `available`
    (scratch, which reads no data, left out)."""

    return [name for name, g in METHODS.items() if g.losses and set(g.modalities) <= available]


def downstream_tasks(trajectory: dict[str, Any], available: set[str]) -> list[str]:
    """What a trajectory can serve beyond pretraining: visual odometry (ground-truth poses, and
    flow or RGB frames to compute it from), the online depth probe (RGB and depth) and the
    ego-motion probe (poses and flow)."""
    posed = bool(trajectory["num_poses"])
    tasks = []
    if posed and {"flow", "rgb"} & available:
        tasks.append("vo")
    if {"rgb", "depth"} <= available:
        tasks.append("depth probe")
    if posed and "flow" in available:
        tasks.append("ego-motion probe")
    return tasks


def _check_file(path: str, kind: str, values: bool) -> tuple[tuple[int, int] | None, list[str]]:
    """Decodes `path` whole (or reads its header, without `values`); its (height, width) and problems."""
    dtypes, channels = EXPECTED.get(kind, (set(), set()))
    try:
        if values:
            data = _loader.decode_file(path)
            shape, dtype = data.shape, str(data.dtype)
        else:
            p = _loader.probe_file(path)
            shape, dtype, data = (p["height"], p["width"], p["channels"]), p["dtype"], None
    except LoaderError as e:
        return None, [str(e)]
    problems = []
    if dtypes and dtype not in dtypes:
        problems.append(f"{path}: dtype {dtype}, a {kind} stream needs {' or '.join(sorted(dtypes))}")
    if channels and shape[2] not in channels:
        problems.append(f"{path}: {shape[2]} channels, a {kind} stream needs {sorted(channels)}")
    if data is not None and path.endswith(".npy"):
        if kind == "mask":
            bad = set(np.unique(data).tolist()) - MASK_VALUES
            if bad:
                problems.append(f"{path}: flow mask values {sorted(bad)[:5]} (expected {sorted(MASK_VALUES)})")
        elif kind in ("depth", "flow") and data.dtype.kind == "f" and not np.isfinite(data).all():
            problems.append(f"{path}: {int(np.isnan(data).sum())} NaN and {int(np.isinf(data).sum())} inf values")
    return (shape[0], shape[1]), problems


def _check_files(paths: Sequence[str], kind: str, report: TrajectoryReport, values: bool, tick: Tick,
                 pool: ThreadPoolExecutor) -> None:
    """Every file of one stream (decoded in parallel: the decoder releases the GIL), and one size."""
    size: tuple[int, int] | None = None
    for path, (here, problems) in zip(paths, pool.map(lambda p: _check_file(p, kind, values), paths), strict=True):
        tick()
        for problem in problems:
            report.add(problem)
        if here is not None:
            if size is None:
                size = here
            elif here != size:
                report.add(f"{path}: {here[0]}x{here[1]}, the stream's first file is {size[0]}x{size[1]}")


def _tartanair_folders(root: Path) -> Iterator[Path]:
    """Trajectory folders under `root` (itself, an environment or a whole tree), as the index finds them."""
    def is_trajectory(d: Path) -> bool:
        return (d / "image_left").is_dir() or (d / "pose_left.txt").is_file()

    if is_trajectory(root):
        yield root
        return
    for dirpath, dirnames, _ in os.walk(root):
        here = Path(dirpath)
        if len(here.relative_to(root).parts) >= 4:
            dirnames.clear()
            continue
        for name in sorted(dirnames):
            if is_trajectory(here / name):
                yield here / name
        dirnames[:] = sorted(n for n in dirnames if not is_trajectory(here / n))


def _walk_tartanair(folder: Path, report: TrajectoryReport, values: bool, tick: Tick, pool: ThreadPoolExecutor) -> None:
    """Checks a TartanAir trajectory folder stream by stream, without the index: each missing or
    surplus file named (against the RGB frames), each file decoded."""
    found: dict[str, tuple[dict[int, str], str, bool, str, str]] = {}
    for name, sub, suffix, kind, pair in _loader.tartanair_streams():
        d = folder / sub
        if not d.is_dir():
            continue
        numbered: dict[int, str] = {}
        for f in sorted(d.iterdir()):
            if not f.name.endswith(suffix):
                continue
            head = f.name[: -len(suffix)].split("_")[0]
            if head.isdigit():
                numbered[int(head)] = str(f)
            else:
                report.add(f"{f}: not a frame-numbered file name (NNNNNN{'_MMMMMM' if pair else ''}{suffix})")
        if numbered:
            found[name] = (numbered, kind, pair, sub, suffix)
    per_frame = [n for n, v in found.items() if not v[2]]
    reference = "rgb" if "rgb" in found else max(per_frame, key=lambda n: len(found[n][0]), default=None)
    frames = (max(found[reference][0]) + 1) if reference else 0
    for name, (numbered, kind, pair, sub, suffix) in found.items():
        report.frames[name] = len(numbered)
        expected = set(range(frames - 1 if pair else frames))
        for n in sorted(expected - set(numbered)):
            file = f"{n:06d}_{n + 1:06d}{suffix}" if pair else f"{n:06d}{suffix}"
            report.add(f"{folder / sub / file}: missing ({reference} has {frames} frames)")
        for n in sorted(set(numbered) - expected):
            report.add(f"{numbered[n]}: beyond the {frames} frames of {reference}")
        _check_files([numbered[n] for n in sorted(numbered)], kind, report, values, tick, pool)


def _tartanair_files(folders: Sequence[Path]) -> int:
    subs = {s[1] for s in _loader.tartanair_streams()}
    return sum(sum(1 for _ in (f / sub).iterdir()) for f in folders for sub in subs if (f / sub).is_dir())


def _index_one(folder: Path) -> tuple[dict[str, Any] | None, str | None]:
    """The index's view of one TartanAir trajectory folder, or why it refuses it."""
    try:
        return _loader.Dataset(folder).trajectories()[0], None
    except LoaderError as e:
        return None, str(e)


def verify(root: str | Path, values: bool = True, progress: bool = False, threads: int = 0) -> dict[str, Any]:
    """Checks the dataset at `root`; returns the report (``ok``, ``trajectories``, ``damaged``,
    ``summary``) that ``--json`` prints. `values` decodes every file whole and checks its values;
    without it only headers are read.

    Raises:
        compass.LoaderError: `root` holds no dataset at all (missing, no layout).
    """
    root = Path(root)
    folders: list[Path] = list(_tartanair_folders(root)) if root.is_dir() else []
    try:
        ds: _loader.Dataset | None = _loader.Dataset(root, on_error="skip")
    except LoaderError:
        if not folders:  # a TartanAir tree whose every trajectory is damaged is still walked
            raise
        ds = None
    layout = ds.layout if ds is not None else "tartanair"
    bar: Any = None
    if progress:
        from tqdm import tqdm

        total = _tartanair_files(folders) if layout == "tartanair" else sum(
            s["count"] for t in ds.trajectories() for s in t["streams"].values())  # type: ignore[union-attr]
        bar = tqdm(total=total, desc=f"verify {root}", unit="file", file=sys.stderr)

    def tick() -> None:
        if bar is not None:
            bar.update(1)

    reports: list[tuple[TrajectoryReport, dict[str, Any] | None]] = []
    with ThreadPoolExecutor(max_workers=threads or os.cpu_count() or 1) as pool:
        if layout == "tartanair":
            for folder in folders:
                indexed, reason = _index_one(folder)
                report = TrajectoryReport(id=indexed["id"] if indexed else "/".join(folder.resolve().parts[-3:]))
                if reason is not None:
                    report.add(f"cannot be indexed: {reason}")
                _walk_tartanair(folder, report, values, tick, pool)
                reports.append((report, indexed))
        else:
            assert ds is not None
            for i, t in enumerate(ds.trajectories()):
                report = TrajectoryReport(id=t["id"], frames={n: s["count"] for n, s in t["streams"].items()})
                for name, stream in t["streams"].items():
                    _check_files([str(p) for p in ds.stream_files(i, name)], stream["kind"], report, values, tick, pool)
                reports.append((report, t))
            reports += [(TrajectoryReport(id=tid, problems=[f"cannot be indexed: {reason}"]), None)
                        for tid, reason in ds.skipped]
    if bar is not None:
        bar.close()
    for report, indexed in reports:
        if indexed is not None and report.ok:
            report.derivable = sorted(set(indexed["derivable"]) - set(indexed["streams"]))
            available = available_streams(indexed, "auto")
            report.presets = trainable_presets(available)
            report.tasks = downstream_tasks(indexed, available)
            report.posed = bool(indexed["num_poses"])
    damaged = [r.id for r, _ in reports if not r.ok]
    return {
        "root": str(root),
        "layout": layout,
        "ok": not damaged,
        "damaged": damaged,
        "summary": {"trajectories": len(reports), "damaged": len(damaged),
                    "files": sum(sum(r.frames.values()) for r, _ in reports),
                    "problems": sum(len(r.problems) + r.more for r, _ in reports)},
        "trajectories": [{**asdict(r), "ok": r.ok} for r, _ in reports],
    }


def _print(report: dict[str, Any]) -> None:
    for t in report["trajectories"]:
        frames = ", ".join(f"{n} {c}" for n, c in t["frames"].items())
        print(f"{'ok     ' if t['ok'] else 'DAMAGED'} {t['id']}" + (f" ({frames})" if frames else ""))
        if t["ok"]:
            derivable = f"derivable: {', '.join(t['derivable'])}; " if t["derivable"] else ""
            print(f"    {derivable}trains: {', '.join(t['presets']) or 'no preset'}; serves: "
                  + (", ".join(t["tasks"]) or "nothing downstream")
                  + ("" if t["posed"] else " (no poses: visual odometry and the ego-motion probe need them)"))
        for p in t["problems"]:
            print(f"    {p}")
        if t["more"]:
            print(f"    ... and {t['more']} more")
    s = report["summary"]
    print(f"{s['trajectories']} trajectories, {s['files']} files: {s['damaged']} damaged, {s['problems']} problems")
    if report["damaged"]:
        print("leave them out with Dataset(root, exclude=[...]) or train with --on-error skip")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m compass.data.verify",
               description="Check a dataset (TartanAir, KITTI or a manifest) before a long run: every file decoded, "
               "sizes, dtypes and values, pose and frame counts, every problem of a trajectory at once; the streams "
               "it has or can derive and the presets that can train on it. Exits 1 if anything is wrong, 2 for a "
               "usage error.")
    p.add_argument("root", help="the dataset folder (or a manifest .json)")
    p.add_argument("--json", action="store_true", help="print the report as JSON (the 'damaged' list can be passed to "
                   "Dataset(..., exclude=...))")
    p.add_argument("--headers-only", action="store_true",
                   help="read file headers only (faster; misses truncated files and skips the NaN/inf and flow-mask "
                   "value checks)")
    p.add_argument("--threads", type=int, default=0, help="decoding threads (0, the default: every core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        report = verify(args.root, values=not args.headers_only, progress=not args.quiet and not args.json,
                        threads=args.threads)
    except (LoaderError, OSError) as e:  # an unreadable folder: one line naming it
        return fail("compass.data.verify", e)
    except KeyboardInterrupt:
        print("compass.data.verify: interrupted (nothing was written)", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        _print(report)
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
