"""``python -m compass.features CHECKPOINT DATA --out DIR``: a trained encoder's features of every
frame of one's own data, per trajectory, for kNN or linear evaluation.

For each trajectory of DATA (any layout the loader reads) it writes ``DIR/NAME.npy``, float32
``(frames, num_features)`` (the encoder's output pooled over space, one row a frame, in time
order), and ``DIR/NAME_times.npy``, each row's frame time in seconds; ``DIR/features.json`` lists
the trajectories, the files and the encoder's input contract. Frames are read as the encoder's
training read them (its size, depth and flow scales), without augmentation; a trajectory
that lacks the encoder's stream is left out and named.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from compass.data.flow import available_streams
from compass.data.loader import LoaderConfig, TorchClipLoader, open_dataset
from compass.errors import LoaderError
from compass.inference import InputContract, contract_of
from compass.linear_probe import encode
from compass.training import progress
from compass.utils.cli import Parser, fail, image_size, nonneg_int, positive_int
from compass.utils.dist import pick_device
from compass.utils.files import atomic_write, output_folder, safe_name, write_json_atomic
from compass.utils.images import rgb_to_float
from compass.weights import load_encoder

__all__ = ["main", "trajectory_features"]


def _frames(contract: InputContract, size: tuple[int, int], batch_size: int, threads: int) -> LoaderConfig:
    """One frame per clip, every frame, in order, at the encoder's size and scales, unaugmented."""
    return LoaderConfig(modalities=(contract.modality,), batch_size=batch_size, num_blocks=1, block_len=1, start_step=1,
                        size=size, shuffle=False, drop_last=False, allow_overlap=True, depth_scale=contract.depth_scale,
                        depth_max=contract.depth_max, flow_scale=contract.flow_scale, num_threads=threads)


def trajectory_features(encoder: torch.nn.Module, root: str | Path, trajectory: str, size: tuple[int, int],
                        batch_size: int = 64, threads: int = 0, device: torch.device | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The features ``(frames, num_features)`` of every frame of `trajectory` (an id of
    ``Dataset.trajectories()``) and the frames' times."""
    contract = contract_of(encoder)
    dataset = open_dataset(root, trajectories=[trajectory], modalities=[contract.modality])
    loader = TorchClipLoader(dataset, _frames(contract, size, batch_size, threads))
    dev = device or next(encoder.parameters()).device
    times = np.asarray(dataset.stream_times(0, contract.modality), np.float64)
    frames: list[int] = []

    def inputs() -> Iterator[torch.Tensor]:
        for batch in loader:
            frames.extend(int(f) for f in batch["frames"][:, 0, 0].tolist())
            x = batch[contract.modality][:, 0]  # (B, C, 1, H, W), scaled by the loader
            yield rgb_to_float(x) if contract.modality == "rgb" else x.float()

    pooled = encode(encoder, inputs(), dev) if len(loader) else np.zeros((0, contract.num_features))
    order = np.argsort(frames, kind="stable")
    features = pooled[order]
    return features.astype(np.float32), times[np.asarray(frames, int)[order]] if frames else times[:0]


def _save(path: Path, array: np.ndarray) -> None:
    """`array` as ``.npy`` at `path`, written whole or not at all."""
    def write(tmp: Path) -> None:
        with tmp.open("wb") as f:
            np.save(f, array)

    atomic_write(path, write)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m compass.features",
               description="A trained encoder's features of every frame of a dataset, one .npy per trajectory (with the "
               "frames' times), for kNN or linear evaluation.")
    p.add_argument("checkpoint", help="a pretraining or fine-tuned checkpoint, or its run folder")
    p.add_argument("data", help="the dataset (TartanAir or KITTI layout, or a manifest)")
    p.add_argument("--out", type=Path, required=True, help="the folder the features go to (created)")
    p.add_argument("--modality", default="rgb", help="which encoder and stream (rgb, depth, flow; default rgb)")
    p.add_argument("--size", type=image_size, default=None,
                   help="frames' WIDTHxHEIGHT (default: the size the encoder was trained at, else 64x64)")
    p.add_argument("--batch-size", type=positive_int, default=64, help="frames per batch (default 64)")
    p.add_argument("--threads", type=nonneg_int, default=0, help="loader threads (default 0: every core)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"], help="auto picks CUDA when available")
    p.add_argument("--quiet", action="store_true", help="the summary line only")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except (LoaderError, ValueError, OSError) as e:
        return fail("compass.features", e)
    except KeyboardInterrupt:
        print(f"compass.features: interrupted; the trajectories written so far stay in {args.out}", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace) -> int:
    if not Path(args.data).exists():
        raise FileNotFoundError(f"{args.data}: no such dataset")
    device = pick_device(args.device)
    encoder, _ = load_encoder(args.checkpoint, args.modality)
    encoder = encoder.to(device)
    contract = contract_of(encoder)
    size = args.size or contract.size or (64, 64)
    out = output_folder(args.out)
    trajectories = open_dataset(args.data, on_error="skip").trajectories()
    usable = [t for t in trajectories if args.modality in available_streams(t)]
    left_out = [str(t["id"]) for t in trajectories if args.modality not in available_streams(t)]
    if not usable:
        raise ValueError(f"{args.data}: no trajectory has {args.modality} (of {len(trajectories)})")
    written: list[dict[str, Any]] = []
    bar = progress(len(usable), desc="features", unit="trajectory", enabled=not args.quiet)
    for t in usable:
        features, times = trajectory_features(encoder, args.data, str(t["id"]), size, args.batch_size, args.threads, device)
        name = safe_name(str(t["id"]))
        _save(out / f"{name}.npy", features)
        _save(out / f"{name}_times.npy", times)
        written.append({"trajectory": t["id"], "features": f"{name}.npy", "times": f"{name}_times.npy", "frames": len(features)})
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    write_json_atomic(out / "features.json", {"checkpoint": str(args.checkpoint), "modality": args.modality,
                                              "size": list(size), "contract": asdict(contract), "trajectories": written,
                                              "left_out": left_out})
    frames = sum(w["frames"] for w in written)
    print(f"compass.features: {frames} frames of {len(written)} trajectories ({contract.num_features} features each) in {out}"
          + (f"; left out {len(left_out)} without {args.modality}: {', '.join(left_out)}" if left_out else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
