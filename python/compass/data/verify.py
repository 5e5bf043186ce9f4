"""``python -m compass.data.verify ROOT``: checks a dataset before a long run.

For every trajectory the loader can index (TartanAir, KITTI or a manifest): that it can be
indexed at all (pose lines, frame counts that agree between streams, calibration), then every
file of every stream: that it is there, is a regular file, and decodes to the dtype and channel
count its stream needs at one size per stream; with data checks (the default) also that depth
and flow hold no NaN or inf and flow masks only TartanAir's values. Images are checked from their
headers; ``.npy`` arrays are read whole for the value checks (``--headers-only`` skips those).

It prints a line per trajectory and a summary, or a JSON report with ``--json``, and exits 1
when anything is wrong. A damaged trajectory can then be left out of training:
``Dataset(root, exclude=report["damaged"])``, or ``on_error="skip"`` (``python -m
compass.pretrain --on-error skip``) to leave out whatever cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from compass import _loader
from compass.errors import LoaderError
from compass.utils.cli import Parser

__all__ = ["TrajectoryReport", "main", "verify"]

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


@dataclass
class TrajectoryReport:
    """What is wrong with one trajectory (nothing, if ``problems`` is empty)."""

    id: str
    frames: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    more: int = 0  # problems beyond the first MAX_PROBLEMS

    def add(self, problem: str) -> None:
        if len(self.problems) < MAX_PROBLEMS:
            self.problems.append(problem)
        else:
            self.more += 1

    @property
    def ok(self) -> bool:
        return not self.problems


def _check_values(path: str, kind: str, report: TrajectoryReport) -> None:
    if kind not in ("depth", "flow", "mask") or not path.endswith(".npy"):
        return
    data = _loader.decode_file(path)
    if kind == "mask":
        bad = set(np.unique(data).tolist()) - MASK_VALUES
        if bad:
            report.add(f"{path}: flow mask values {sorted(bad)[:5]} (expected {sorted(MASK_VALUES)})")
    elif data.dtype.kind == "f" and not np.isfinite(data).all():
        report.add(f"{path}: {int(np.isnan(data).sum())} NaN and {int(np.isinf(data).sum())} inf values")


def _check_stream(ds: _loader.Dataset, index: int, name: str, kind: str, report: TrajectoryReport,
                  values: bool, tick: Callable[[], None]) -> None:
    dtypes, channels = EXPECTED.get(kind, (set(), set()))
    size: tuple[int, int] | None = None
    for path in ds.stream_files(index, name):
        tick()
        try:
            p = _loader.probe_file(path)
            if dtypes and p["dtype"] not in dtypes:
                report.add(f"{path}: dtype {p['dtype']}, a {kind} stream needs {' or '.join(sorted(dtypes))}")
            if channels and p["channels"] not in channels:
                report.add(f"{path}: {p['channels']} channels, a {kind} stream needs {sorted(channels)}")
            here = (p["height"], p["width"])
            if size is None:
                size = here
            elif here != size:
                report.add(f"{path}: {here[0]}x{here[1]}, the stream's first file is {size[0]}x{size[1]}")
            if values:
                _check_values(str(path), kind, report)
        except LoaderError as e:
            report.add(str(e))


def verify(root: str | Path, values: bool = True, progress: bool = False) -> dict[str, Any]:
    """Checks the dataset at `root`; returns the report (``ok``, ``trajectories``, ``damaged``,
    ``summary``) that ``--json`` prints.

    Raises:
        compass.LoaderError: The root cannot be indexed at all (missing, no layout).
    """
    ds = _loader.Dataset(root, on_error="skip")
    reports = [TrajectoryReport(id=tid, problems=[f"cannot be indexed: {reason}"]) for tid, reason in ds.skipped]
    trajectories = ds.trajectories()
    total = sum(s["count"] for t in trajectories for s in t["streams"].values())
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"verify {root}", unit="file", file=sys.stderr)

    def tick() -> None:
        if bar is not None:
            bar.update(1)

    for i, t in enumerate(trajectories):
        report = TrajectoryReport(id=t["id"], frames={n: s["count"] for n, s in t["streams"].items()})
        for name, stream in t["streams"].items():
            _check_stream(ds, i, name, stream["kind"], report, values, tick)
        reports.append(report)
    if bar is not None:
        bar.close()
    damaged = [r.id for r in reports if not r.ok]
    return {
        "root": str(root),
        "layout": ds.layout,
        "ok": not damaged,
        "damaged": damaged,
        "summary": {"trajectories": len(reports), "damaged": len(damaged), "files": total,
                    "problems": sum(len(r.problems) + r.more for r in reports)},
        "trajectories": [{**asdict(r), "ok": r.ok} for r in reports],
    }


def _print(report: dict[str, Any]) -> None:
    for t in report["trajectories"]:
        frames = ", ".join(f"{n} {c}" for n, c in t["frames"].items())
        print(f"{'ok     ' if t['ok'] else 'DAMAGED'} {t['id']}" + (f" ({frames})" if frames else ""))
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
                                description="Check a dataset (TartanAir, KITTI or a manifest) before a long run: every stream's "
                                "files, sizes, dtypes and values, pose and frame counts. Exits 1 if anything is wrong.")
    p.add_argument("root", help="the dataset folder (or a manifest .json)")
    p.add_argument("--json", action="store_true", help="print the report as JSON (the 'damaged' list can be passed to "
                   "Dataset(..., exclude=...))")
    p.add_argument("--headers-only", action="store_true",
                   help="check file headers only (faster; skips the NaN/inf and flow-mask value checks)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        report = verify(args.root, values=not args.headers_only, progress=not args.quiet and not args.json)
    except LoaderError as e:
        print(f"compass.data.verify: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        _print(report)
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
