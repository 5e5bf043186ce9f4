"""ONNX export of a trained encoder, checked against torch with onnxruntime when installed
(``pip install compass[onnx]``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from compass.utils.files import atomic_write

__all__ = ["export_onnx"]


def export_onnx(model: nn.Module, example: torch.Tensor, path: str | Path, atol: float = 1e-4) -> float | None:
    """Writes `model` (in eval mode) as ONNX for inputs shaped like `example`; returns the largest
    absolute difference between onnxruntime's and torch's outputs, or None without onnxruntime.

    Raises:
        RuntimeError: The outputs differ by more than `atol`.
    """
    model = model.eval()
    path = Path(path)
    with torch.no_grad():
        expected = model(example).numpy()
        atomic_write(path, lambda p: torch.onnx.export(
            model, (example,), str(p), input_names=["input"], output_names=["output"], dynamo=False,
            dynamic_axes={"input": {0: "batch"}, "output": {0: "batch"}}))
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
