"""``python -m compass.data.flow ROOT``: writes the optical flow a dataset lacks.

TartanAir's flow is its largest download, and many users fetch only images, depth and poses;
KITTI odometry has no flow at all. For every trajectory (TartanAir or KITTI layout) this writes
``flow/NNNNNN_MMMMMM_flow.npy`` (float32, H x W x 2, u right, v down, pixels) and
``..._mask.npy`` (uint8, TartanAir's values: 0 valid, 10 occluded, 100 out of view) for each
pair of consecutive frames that lacks them, by one of two methods:

- ``depth_pose``: reprojects each pixel's depth with the two poses (exact for static scenes, as
  TartanAir derives its own flow). The loader derives the same flow on the fly
  (``flow_source="auto"``), so writing it only trades disk for decode time.
- ``dis``: OpenCV's DIS optical flow on the RGB frames, for image-only sequences. It is a poor
  substitute where the camera moves fast near surfaces (tens of pixels off against depth_pose
  flow) and good to about half a pixel on slow frames; its mask marks only flow that leaves the
  view.

``auto`` (the default) takes ``depth_pose`` where a trajectory has depth, poses and intrinsics,
``dis`` elsewhere. Files are written in parallel, each atomically (a temporary file renamed), and
a pair whose two files exist is skipped, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from compass import _loader
from compass.data.flow_colour import preview
from compass.errors import LoaderError
from compass.utils.cli import Parser, fail, nonneg_int
from compass.utils.files import atomic_write

__all__ = ["MASK_OUT_OF_VIEW", "FlowJob", "available_streams", "describe", "dis_flow", "main", "plan", "write_flow", "write_jobs"]

METHODS = ("auto", "depth_pose", "dis")
MASK_OUT_OF_VIEW = 100  # TartanAir's mask value for flow that leaves the image


def available_streams(trajectory: dict[str, Any], flow_source: str = "auto") -> set[str]:
    """The streams a loader with `flow_source` can read from an indexed trajectory (a dict of
    ``Dataset.trajectories()``): its files' streams, and flow derived from depth and poses."""
    files = set(trajectory["streams"])
    derived = set(trajectory["derivable"])
    if flow_source == "files":
        return files
    if flow_source == "depth_pose":
        return (files - {"flow", "flow_mask"}) | derived
    return files | derived


def dis_flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """OpenCV's DIS optical flow (medium preset) from RGB `a` to `b`: (H, W, 2), u right, v down.

    The one DIS implementation of the package: the flow command and visual odometry's
    image-only sequences both use it."""
    import cv2

    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)  # type: ignore[attr-defined]
    ga, gb = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (a, b))
    return np.asarray(dis.calc(ga, gb, None), np.float32)


def out_of_view_mask(flow: np.ndarray) -> np.ndarray:
    """TartanAir's mask for flow without depth: 100 where a pixel lands outside the image."""
    h, w = flow.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    u, v = xx + flow[..., 0], yy + flow[..., 1]
    inside = (u >= -0.5) & (v >= -0.5) & (u < w - 0.5) & (v < h - 0.5)
    return np.where(inside, 0, MASK_OUT_OF_VIEW).astype(np.uint8)


@dataclass(frozen=True)
class FlowJob:
    """One trajectory's missing flow: which method, and the frame pairs to write."""

    index: int  # the trajectory's number in the index
    id: str
    folder: Path  # where flow/ goes
    method: str  # depth_pose or dis
    pairs: tuple[int, ...]  # the pairs to write; sample i: frame i to i + 1
    present: int = 0  # pairs whose files are there already


def _names(folder: Path, frame_names: Sequence[str], i: int) -> tuple[Path, Path]:
    """The TartanAir names of the flow pair (i, i + 1), numbered as the frames' files are."""
    a, b = frame_names[i], frame_names[i + 1]
    return folder / "flow" / f"{a}_{b}_flow.npy", folder / "flow" / f"{a}_{b}_mask.npy"


def _frame_names(ds: _loader.Dataset, index: int) -> list[str]:
    # image_left/000012_left.png and image_2/000012.png both start with the frame's number.
    return [Path(p).name.split("_")[0].split(".")[0] for p in ds.stream_files(index, "rgb")]


def plan(root: str | Path, method: str = "auto", trajectories: Sequence[str] | None = None) -> tuple[
        _loader.Dataset, list[FlowJob]]:
    """The index of `root` (flow streams left out, so that a half-written flow folder does not
    stop it) and a job per trajectory: the method it takes, the pairs to write (none when its
    flow is complete) and how many are there already.

    Raises:
        ValueError: a trajectory cannot use the method asked for (named), or the layout has no
            place for flow files (a manifest).
        compass.LoaderError: the root cannot be indexed.
    """
    if method not in METHODS:
        raise ValueError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    ds = _loader.Dataset(str(root), trajectories=list(trajectories) if trajectories else None,
                         modalities=["rgb", "depth"])
    if ds.layout == "manifest":
        raise ValueError(f"{root}: a manifest names its files itself; write flow beside its frames and list it there")
    jobs = []
    for i, t in enumerate(ds.trajectories()):
        derivable = "flow" in t["derivable"]
        chosen = method if method != "auto" else ("depth_pose" if derivable else "dis")
        if chosen == "depth_pose" and not derivable:
            raise ValueError(f"{t['path']}: --method depth_pose needs depth, poses and intrinsics; trajectory {t['id']} "
                             "lacks them (--method dis computes flow from the images)")
        if "rgb" not in t["streams"]:
            raise ValueError(f"{t['path']}: trajectory {t['id']} has no RGB frames to number its flow files by")
        names = _frame_names(ds, i)
        missing = tuple(k for k in range(len(names) - 1) if not all(p.is_file() for p in _names(Path(t["path"]), names, k)))
        jobs.append(FlowJob(i, t["id"], Path(t["path"]), chosen, missing, len(names) - 1 - len(missing)))
    return ds, jobs


def _save(path: Path, array: np.ndarray) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.save would add .npy to the temporary name
            np.save(f, array)
            f.flush()
            os.fsync(f.fileno())

    atomic_write(path, write)


def _compute(ds: _loader.Dataset, job: FlowJob, frames: list[str], k: int) -> None:
    flow_path, mask_path = _names(job.folder, frames, k)
    if job.method == "depth_pose":
        flow, mask = ds.derive_flow(job.index, k)
        if not np.isfinite(flow).all():  # what the loader refuses to train on is not written either
            depth = ds.stream_files(job.index, "depth")
            raise ValueError(f"{depth[k]}: the flow to {Path(depth[k + 1]).name} is not finite (NaN or infinite depth, or "
                             f"a pose out of range at frame {k} or {k + 1}); nothing written for this pair")
    else:
        files = ds.stream_files(job.index, "rgb")
        a, b = (_loader.decode_file(str(files[j]))[..., :3] for j in (k, k + 1))
        flow = dis_flow(np.ascontiguousarray(a), np.ascontiguousarray(b))
        mask = out_of_view_mask(flow)
    # The mask first: a pair counts as done once its flow file exists beside its mask.
    _save(mask_path, mask)
    _save(flow_path, flow)


def write_flow(root: str | Path, method: str = "auto", trajectories: Sequence[str] | None = None,
               threads: int = 0, progress: bool = True, log: Callable[[str], Any] = print) -> int:
    """Writes every missing flow pair under `root`; returns the number of pairs written (see
    :func:`describe` for the line that says what was done).

    Raises:
        ValueError, compass.LoaderError: as :func:`plan`; a frame that cannot be read (named).
    """
    ds, jobs = plan(root, method, trajectories)
    return write_jobs(ds, jobs, threads, progress, log)


def write_jobs(ds: _loader.Dataset, jobs: Sequence[FlowJob], threads: int = 0, progress: bool = True,
               log: Callable[[str], Any] = print) -> int:
    """Writes the pairs of :func:`plan`'s `jobs`; returns how many."""
    todo = [j for j in jobs if j.pairs]
    total = sum(len(j.pairs) for j in todo)
    for j in todo:
        log(f"{j.id}: {len(j.pairs)} flow pairs to write ({j.method})")
    if not total:
        return 0
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="flow", unit="pair", file=sys.stderr)
    workers = threads or os.cpu_count() or 1
    frames = {j.index: _frame_names(ds, j.index) for j in todo}
    for j in todo:
        (j.folder / "flow").mkdir(exist_ok=True)
    # The native calls release the GIL, and so does OpenCV: threads run in parallel.
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = [pool.submit(_compute, ds, j, frames[j.index], k) for j in todo for k in j.pairs]
        for f in futures:
            f.result()
            if bar is not None:
                bar.update(1)
    except BaseException:
        # An error or a stop: the pairs not started are dropped, the few running finish (each
        # file is written whole or not at all), so a stop takes about one pair's time.
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)
        if bar is not None:
            bar.close()
    return total


def describe(jobs: Sequence[FlowJob]) -> str:
    """What a call wrote: pairs per method, and those already present."""
    by_method: dict[str, int] = {}
    for j in jobs:
        if j.pairs:
            by_method[j.method] = by_method.get(j.method, 0) + len(j.pairs)
    wrote = ", ".join(f"{n} by {m}" for m, n in sorted(by_method.items()))
    present = sum(j.present for j in jobs)
    return (f"wrote {sum(by_method.values())} flow pairs" + (f" ({wrote})" if wrote else "")
            + f"; {present} already present, in {len(jobs)} trajectories")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m compass.data.flow",
               description="Write the optical flow (and its TartanAir mask) that a TartanAir or KITTI dataset lacks, "
               "for each pair of consecutive frames. Resumable: pairs already written are skipped.")
    p.add_argument("root", help="the dataset folder (an environment or one trajectory works too)")
    p.add_argument("--method", choices=METHODS, default="auto",
                   help="depth_pose: exact flow from depth, poses and intrinsics (static scenes); dis: OpenCV DIS on the "
                   "RGB frames, for image-only data (poor where the camera moves fast near surfaces); auto (default): "
                   "depth_pose where a trajectory has depth and poses, else dis")
    p.add_argument("--trajectories", default=None,
                   help="comma-separated trajectory ids (full, e.g. office/Easy/P000, or the last part); all by default")
    p.add_argument("--threads", type=nonneg_int, default=0, help="worker threads (0, the default: every core)")
    p.add_argument("--preview", type=Path, default=None,
                   help="write nothing but this PNG: the first frames of the first trajectory (or of --trajectories' "
                   "first) beside their flow as the loader gives it (files, or derived), in the Middlebury colour wheel")
    p.add_argument("--quiet", action="store_true", help="no progress bar, only the summary line")
    return p


def _previewed(root: str, trajectories: Sequence[str] | None) -> str:
    """The trajectory a preview shows: the first (of `trajectories`, where given) with RGB and flow.

    Raises:
        ValueError: None has both (flow files, or depth and poses to derive flow from).
    """
    ds = _loader.Dataset(str(root), trajectories=list(trajectories) if trajectories else None, on_error="skip")
    usable = [str(t["id"]) for t in ds.trajectories() if {"rgb", "flow"} <= available_streams(t)]
    if not usable:
        raise ValueError(f"{root}: no trajectory with RGB and flow (flow files, or depth and poses to derive it from)")
    return usable[0]


class _Stop(Exception):
    """SIGINT or SIGTERM arrived (raised in the main thread by the handler)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_stop(signum: int, _frame: Any) -> None:
    raise _Stop(signum)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    trajectories = [t for t in args.trajectories.split(",") if t] if args.trajectories else None
    if args.preview is not None:
        try:
            written = preview(args.root, args.preview, _previewed(args.root, trajectories))
        except (ValueError, LoaderError, OSError) as e:
            return fail("compass.data.flow", e)
        print(f"wrote {written}: RGB frames (left) and their flow to the next frame (right)")
        return 0
    previous = {s: signal.signal(s, _raise_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        ds, jobs = plan(args.root, args.method, trajectories)
        write_jobs(ds, jobs, args.threads, progress=not args.quiet, log=(lambda _: None) if args.quiet else print)
    except (ValueError, LoaderError, OSError) as e:
        return fail("compass.data.flow", e)
    except _Stop as e:
        print(f"compass.data.flow: {e}: stopped; the pairs written are kept whole, run the same command again to write "
              "the rest", file=sys.stderr)
        return 128 + e.signum
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"{args.root}: {describe(jobs)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
