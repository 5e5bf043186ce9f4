"""``python -m compass.data.flow ROOT``: writes the optical flow a dataset lacks.

TartanAir's flow is its largest download, and many users fetch only images, depth and poses;
KITTI odometry has no flow at all. For every trajectory (TartanAir or KITTI layout) this writes
``flow/NNNNNN_MMMMMM_flow.npy`` (float32, H x W x 2, u right, v down, pixels) and
``..._mask.npy`` (uint8, TartanAir's values: 0 valid, 10 occluded, 100 out of view) for each
pair of consecutive frames that lacks them, by one of two methods:

- ``depth-pose``: reprojects each pixel's depth with the two poses (exact for static scenes, as
  TartanAir derives its own flow). The loader derives the same flow on the fly
  (``flow_source="auto"``), so writing it only trades disk for decode time.
- ``dis``: OpenCV's DIS optical flow on the RGB frames, for image-only sequences. It is a poor
  substitute where the camera moves fast near surfaces (tens of pixels off against depth-pose
  flow) and good to about half a pixel on slow frames; its mask marks only flow that leaves the
  view.

``auto`` (the default) takes ``depth-pose`` where a trajectory has depth, poses and intrinsics,
``dis`` elsewhere. Files are written in parallel, each atomically (a temporary file renamed), and
a pair whose two files exist is skipped, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from compass import _loader
from compass.errors import LoaderError
from compass.utils.cli import Parser, fail, nonneg_int
from compass.utils.files import atomic_write

__all__ = ["MASK_OUT_OF_VIEW", "FlowJob", "available_streams", "dis_flow", "main", "plan", "write_flow"]

METHODS = ("auto", "depth-pose", "dis")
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
    method: str  # depth-pose or dis
    pairs: tuple[int, ...]  # sample i: frame i to i + 1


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
    stop it) and a job per trajectory with flow pairs to write.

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
        chosen = method if method != "auto" else ("depth-pose" if derivable else "dis")
        if chosen == "depth-pose" and not derivable:
            raise ValueError(f"{t['path']}: --method depth-pose needs depth, poses and intrinsics; trajectory {t['id']} "
                             "lacks them (--method dis computes flow from the images)")
        if "rgb" not in t["streams"]:
            raise ValueError(f"{t['path']}: trajectory {t['id']} has no RGB frames to number its flow files by")
        names = _frame_names(ds, i)
        missing = tuple(k for k in range(len(names) - 1) if not all(p.is_file() for p in _names(Path(t["path"]), names, k)))
        if missing:
            jobs.append(FlowJob(i, t["id"], Path(t["path"]), chosen, missing))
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
    if job.method == "depth-pose":
        flow, mask = ds.derive_flow(job.index, k)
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
    """Writes every missing flow pair under `root`; returns the number of pairs written.

    Raises:
        ValueError, compass.LoaderError: as :func:`plan`; a frame that cannot be read (named).
    """
    ds, jobs = plan(root, method, trajectories)
    total = sum(len(j.pairs) for j in jobs)
    for j in jobs:
        log(f"{j.id}: {len(j.pairs)} flow pairs to write ({j.method})")
    if not total:
        log(f"{root}: every trajectory has its flow")
        return 0
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="flow", unit="pair", file=sys.stderr)
    workers = threads or os.cpu_count() or 1
    frames = {j.index: _frame_names(ds, j.index) for j in jobs}
    for j in jobs:
        (j.folder / "flow").mkdir(exist_ok=True)
    try:
        # The native calls release the GIL, and so does OpenCV: threads run in parallel.
        with ThreadPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(_compute, ds, j, frames[j.index], k) for j in jobs for k in j.pairs]
            for f in futures:
                f.result()
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return total


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m compass.data.flow",
               description="Write the optical flow (and its TartanAir mask) that a TartanAir or KITTI dataset lacks, "
               "for each pair of consecutive frames. Resumable: pairs already written are skipped.")
    p.add_argument("root", help="the dataset folder (an environment or one trajectory works too)")
    p.add_argument("--method", choices=METHODS, default="auto",
                   help="depth-pose: exact flow from depth, poses and intrinsics (static scenes); dis: OpenCV DIS on the "
                   "RGB frames, for image-only data (poor where the camera moves fast near surfaces); auto (default): "
                   "depth-pose where a trajectory has depth and poses, else dis")
    p.add_argument("--trajectories", default=None,
                   help="comma-separated trajectory ids (full, e.g. office/Easy/P000, or the last part); all by default")
    p.add_argument("--threads", type=nonneg_int, default=0, help="worker threads (0, the default: every core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, only the summary line")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    trajectories = [t for t in args.trajectories.split(",") if t] if args.trajectories else None
    try:
        n = write_flow(args.root, args.method, trajectories, args.threads, progress=not args.quiet,
                       log=(lambda _: None) if args.quiet else print)
    except (ValueError, LoaderError, OSError) as e:
        return fail("compass.data.flow", e)
    print(f"{args.root}: wrote {n} flow pairs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
