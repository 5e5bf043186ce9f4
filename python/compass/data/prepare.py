"""``python -m compass.data.prepare ROOT --size WxH --out DIR``: fills a prepared cache ahead of a run.

Decodes every frame of the chosen streams of every trajectory, resizes it to the training
resolution and keeps it in ``DIR`` (the loader's ``prepared_dir``): a run with the same
``--size`` and resize settings then reads small files instead of decoding photographs, from
its first epoch (crops, flips and colour jitter still vary per epoch, after the cache). Frames
already prepared are only checked, so it resumes where it stopped, and several runs may fill
one folder at once. An entry is tied to its source file's path, size and modification time and
to the settings: a changed frame, or other settings, is a miss, never a wrong frame.

The settings that decide what is prepared are the size and the smallest crop (a crop draws
from a larger base frame) and the depth and flow scaling; they must be the run's. By default
they are a default pretraining run's at ``--scale`` (``cpu``: 64x64, crops down to 0.6, depth and
flow scaled by 0.1; ``paper``: the same at 128x128), so ``prepare ROOT --out DIR`` fills what
``python -m compass.pretrain --data ROOT --prepared-dir DIR`` reads; ``--config RUN/config.json``
takes them from a run's own settings instead, and the flags override either. A run with
``--prepared-dir`` fills the folder during its first epoch as well, and says at its end how many
frames it found there.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from compass import _loader
from compass.data.settings import PRETRAIN_LOADER, PRETRAIN_SIZES, LoaderConfig
from compass.errors import LoaderError
from compass.utils.cli import Parser, fail, fraction, image_size, name_list, nonneg_int, positive_float

__all__ = ["folder_bytes", "main", "prepare", "summary"]

# Frames handed to the native loader per call: the unit of progress.
CHUNK = 256


def prepare(root: str, config: LoaderConfig, progress: bool = True) -> dict[str, Any]:
    """Fills `config.prepared_dir` with every frame of `config.modalities` under `root`;
    returns the frame count and the cache's counters (hits: already prepared).

    Raises:
        compass.LoaderError: the data cannot be indexed, or a frame cannot be read (named).
        ValueError: `config` has no ``prepared_dir``.
    """
    if not config.prepared_dir:
        raise ValueError("prepare needs a prepared_dir")
    ds = _loader.Dataset(root)
    # One clip of one step is enough to open the loader: prepare walks frames, not clips.
    loader = _loader.ClipLoader(ds, replace(config, batch_size=1, num_blocks=1, block_len=1, hard_negatives=0,
                                            shuffle=False).settings())
    total = loader.frame_count()
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"prepare {root}", unit="frame", file=sys.stderr)
    try:
        for start in range(0, total, CHUNK):
            done = loader.prepare(start, min(start + CHUNK, total))
            if bar is not None:
                bar.update(done)
    finally:
        if bar is not None:
            bar.close()
    stats = loader.stats()
    loader.close()
    return {"frames": total, **{k.removeprefix("prepared_"): v for k, v in stats.items() if k.startswith("prepared_")}}


def folder_bytes(folder: str) -> int:
    """The bytes the files under `folder` hold."""
    from pathlib import Path

    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file())


def summary(folder: str, counters: dict[str, int]) -> str:
    """One line of a prepared cache's counters: hits, misses, written, damaged, and its size."""
    damaged = counters.get("damaged", 0)
    return (f"prepared cache {folder}: {counters.get('hits', 0)} frames found, {counters.get('misses', 0)} missed, "
            f"{counters.get('written', 0)} written" + (f", {damaged} damaged entries decoded again" if damaged else "")
            + f"; {folder_bytes(folder) / 2**30:.2f} GB on disk")


# The flags that override a loader setting of the same name (left out: the scale's or the config's).
LOADER_FLAGS = ("modalities", "size", "crop_scale", "depth_max", "depth_scale", "flow_scale", "flow_source")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m compass.data.prepare",
               description="Decode a dataset's frames once, at the training resolution, into a folder that the loader "
               "(prepared_dir; python -m compass.pretrain --prepared-dir) reads instead of decoding.")
    p.add_argument("root", help="the dataset folder (TartanAir, KITTI) or a manifest .json")
    p.add_argument("--out", required=True, help="the prepared folder (created if needed; shared by runs)")
    p.add_argument("--config", default=None,
                   help="a run's config.json (python -m compass.pretrain writes it): its loader settings are used, "
                   "the flags below override them")
    p.add_argument("--scale", default="cpu", choices=sorted(PRETRAIN_SIZES),
                   help="the pretraining scale whose default loader settings to prepare for (default cpu: 64x64, crops "
                   "to 0.6, depth and flow x0.1; paper: the same at 128x128); ignored with --config")
    p.add_argument("--size", type=image_size, default=None, help="the run's input WIDTHxHEIGHT, e.g. 64x64 (default: "
                   "the scale's, or the config's)")
    p.add_argument("--modalities", type=name_list, default=None, help="streams to prepare, comma-separated (default rgb,depth,flow)")
    p.add_argument("--crop-scale", type=lambda text: (fraction(text), 1.0), default=None,
                   help="the run's smallest random crop (a fraction of the frame; default: the scale's, 0.6); a crop "
                   "draws from a larger base frame, so it changes what is prepared")
    p.add_argument("--depth-max", type=positive_float, default=None, help="the run's depth clamp (default: the scale's, 100)")
    p.add_argument("--depth-scale", type=positive_float, default=None, help="the run's depth scale (default: the scale's, 0.1)")
    p.add_argument("--flow-scale", type=positive_float, default=None, help="the run's flow scale (default: the scale's, 0.1)")
    p.add_argument("--flow-source", default=None, choices=["auto", "files", "depth_pose"],
                   help="where flow comes from (default auto: files, else derived from depth and poses)")
    p.add_argument("--max-gb", type=positive_float, default=16.0, help="most the folder may hold, GB (default 16)")
    p.add_argument("--threads", type=nonneg_int, default=0, help="decoding threads (0, the default: every core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, only the summary line")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    settings: dict[str, Any] = {"prepared_dir": args.out, "prepared_bytes": int(args.max_gb * 2**30),
                                "num_threads": args.threads}
    settings |= {name: getattr(args, name) for name in LOADER_FLAGS if getattr(args, name) is not None}
    try:
        base = replace(PRETRAIN_LOADER, size=PRETRAIN_SIZES[args.scale])  # a default run's
        if args.config is not None:
            with open(args.config) as f:
                stored = json.load(f)["data"]["loader"]
            base = LoaderConfig.from_dict({k: v for k, v in stored.items() if k in LoaderConfig.__dataclass_fields__})
        config = replace(base, **settings).check()
        result = prepare(args.root, config, progress=not args.quiet)
    except (LoaderError, ValueError, OSError, KeyError, TypeError) as e:
        return fail("compass.data.prepare", ValueError(f"--config {args.config}: no loader settings ({e})")
                    if isinstance(e, KeyError) else e)
    except KeyboardInterrupt:  # every entry is written whole (temp + rename): what is there stays valid
        print(f"compass.data.prepare: interrupted; the frames prepared so far stay in {args.out}, and the same command "
              "continues", file=sys.stderr)
        return 130
    print(f"{result['frames']} frames of {args.root}; " + summary(args.out, result))
    unwritten = result["frames"] - result.get("hits", 0) - result.get("written", 0)
    if unwritten > 0:  # the cache could not keep them (a read-only folder, a full disk, --max-gb reached)
        print(f"compass.data.prepare: error: {unwritten} of {result['frames']} frames could not be kept in {args.out} "
              "(is it writable, is the disk full, is --max-gb reached?); a run would decode them again", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
