"""ONNX export of a trained encoder, checked against torch with onnxruntime when installed
(``pip install compass[onnx]``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from compass.utils.files import atomic_write
from compass.utils.images import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["export_onnx", "input_metadata", "main"]


def input_metadata(modality: str, loader: dict[str, Any] | None = None) -> dict[str, str]:
    """What an exported model's input must be, as ONNX metadata: its layout and how a frame is
    normalised before it goes in (the loader's settings the encoder was trained with, where
    known)."""
    loader = loader or {}
    layout = "float32 [batch, channels, time, height, width]"
    if modality == "rgb":
        norm = (f"RGB in [0, 1] (uint8 / 255), then (x - mean) / std per channel with mean {list(IMAGENET_MEAN)}, "
                f"std {list(IMAGENET_STD)}")
    elif modality == "depth":
        norm = (f"depth in metres, clamped at {loader.get('depth_max')} m, times {loader.get('depth_scale', 1.0)}"
                if loader else "depth in metres, scaled as the training loader's depth_scale and depth_max")
    elif modality == "flow":
        norm = (f"optical flow in output pixels (u right, v down) times {loader.get('flow_scale', 1.0)}"
                if loader else "optical flow in output pixels (u right, v down), times the training loader's flow_scale")
    else:
        norm = f"{modality} as the training loader gives it"
    return {"compass.input_layout": layout, "compass.modality": modality, "compass.input_normalisation": norm}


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


def main(argv: list[str] | None = None) -> int:
    """``python -m compass.export``: the same as ``python -m compass.finetune export``."""
    import sys

    from compass.finetune.__main__ import main as finetune_main

    args = sys.argv[1:] if argv is None else argv
    if args and args[0] in ("-h", "--help"):
        args = ["export", "--help"]
    elif not args or args[0] != "export":
        args = ["export", *args]
    return finetune_main(args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
