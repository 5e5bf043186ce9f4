"""ONNX export of a trained encoder, checked against torch with onnxruntime when installed
(``pip install compass[onnx]``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

from compass.errors import LoaderError
from compass.inference import LAYOUT, InputContract, contract_of
from compass.models.encoders import MODALITY_CHANNELS
from compass.utils.cli import Parser, checkpoint_flag, fail, image_size, positive_int, take_checkpoint
from compass.utils.files import atomic_write, output_file
from compass.weights import load_encoder, load_finetuned

__all__ = ["add_arguments", "export_onnx", "input_metadata", "main", "run"]


def input_metadata(contract: InputContract) -> dict[str, str]:
    """What an exported model's input must be, as ONNX metadata: its layout and how a frame is
    normalised before it goes in (the encoder's contract: the settings it was trained with)."""
    meta = {"compass.input_layout": LAYOUT, "compass.modality": contract.modality,
            "compass.input_normalisation": contract.normalisation(), "compass.num_features": str(contract.num_features)}
    if contract.size is not None:
        meta["compass.trained_size"] = f"{contract.size[1]}x{contract.size[0]}"
    return meta


def export_onnx(model: nn.Module, example: torch.Tensor, path: str | Path, atol: float = 1e-4,
                metadata: dict[str, str] | None = None) -> float | None:
    """Writes `model` (in eval mode) as ONNX for inputs shaped like `example`, with `metadata` in
    the file's metadata properties (:func:`input_metadata`); returns the largest absolute
    difference between onnxruntime's and torch's outputs, or None without onnxruntime.

    Raises:
        RuntimeError: The outputs differ by more than `atol`.
    """
    model = model.eval()
    path = Path(path)

    def write(tmp: Path) -> None:
        import warnings

        with warnings.catch_warnings():
            # The tracer warns about Python conditions on shapes; the outputs are checked against torch below.
            warnings.simplefilter("ignore", getattr(torch.jit, "TracerWarning"))
            torch.onnx.export(model, (example,), str(tmp), input_names=["input"], output_names=["output"], dynamo=False,
                              dynamic_axes={"input": {0: "batch"}, "output": {0: "batch"}})
        if metadata:
            import onnx

            graph = onnx.load(str(tmp))
            for key, value in metadata.items():
                graph.metadata_props.add(key=key, value=value)
            onnx.save(graph, str(tmp))

    with torch.no_grad():
        expected = model(example).numpy()
        atomic_write(path, write)
    try:
        import onnxruntime
    except ImportError:
        return None
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {"input": example.numpy()})[0]
    diff = float(np.abs(got - expected).max())
    if diff > atol:
        raise RuntimeError(f"{path}: onnxruntime output differs from torch by {diff:.2e} (> {atol:.0e})")
    return diff


SUMMARY = "export a trained encoder to ONNX (checked with onnxruntime when installed)"
DESCRIPTION = "Export the encoder of a checkpoint to ONNX and check it against torch."


def add_arguments(e: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The export command's flags (``python -m compass.export`` and ``python -m compass.finetune export``)."""
    checkpoint_flag(e, "a checkpoint (.safetensors with its sidecar, a fine-tuned run folder, or a reference .pth.tar)")
    e.add_argument("--modality", default="rgb", help="which encoder (rgb, depth, flow, seg; default rgb)")
    e.add_argument("--whole", action="store_true",
                   help="a fine-tuned racing or drone model: export encoder and head (clip in, prediction out), at its "
                   "own input size and clip length unless --size / --frames say otherwise")
    e.add_argument("--size", type=image_size, default=None, help="input WIDTHxHEIGHT of the exported graph (default 64x64)")
    e.add_argument("--frames", type=positive_int, default=None, help="frames (T) of the input clip (default 1)")
    e.add_argument("--out", type=Path, required=True,
                   help="a file (NAME.onnx) or a folder: OUT/encoder_MODALITY.onnx, or OUT/model.onnx with --whole")
    e.add_argument("--quiet", action="store_true", help="the written file's line only")
    return e


def run(args: argparse.Namespace) -> int:
    """Exports what `args` name (their checkpoint already taken, see ``take_checkpoint``); prints the file written."""
    torch.manual_seed(0)  # the example input the export traces and checks with
    if args.whole:
        model, task, config, _ = load_finetuned(args.checkpoint)
        h, w = args.size or tuple(config.get("size", (64, 64)))
        example = torch.randn(1, 3, args.frames or task.clip_len, h, w)
        target = output_file(args.out, "model.onnx", (".onnx",))
        meta = input_metadata(contract_of(model.encoder)) | {"compass.task": task.name, "compass.outputs": ", ".join(task.columns)}
        diff = export_onnx(model, example, target, metadata=meta)
    else:
        encoder, _ = load_encoder(args.checkpoint, args.modality, 1.0)
        h, w = args.size or (64, 64)
        example = torch.randn(1, MODALITY_CHANNELS[args.modality], args.frames or 1, h, w)
        target = output_file(args.out, f"encoder_{args.modality}.onnx", (".onnx",))
        diff = export_onnx(encoder, example, target, metadata=input_metadata(contract_of(encoder)))
    check = "onnxruntime not installed: not checked" if diff is None else f"onnxruntime matches torch within {diff:.1e}"
    print(f"wrote {target} ({check})")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m compass.export``: the same as ``python -m compass.finetune export``."""
    parser = add_arguments(Parser(prog="python -m compass.export", description=DESCRIPTION))
    args = parser.parse_args(argv)
    take_checkpoint(args, parser.error)
    try:
        return run(args)
    except (ValueError, OSError, RuntimeError, LoaderError) as e:
        return fail("compass.export", e)


if __name__ == "__main__":
    sys.exit(main())
