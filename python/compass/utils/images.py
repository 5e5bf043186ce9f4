"""RGB as the encoders take it: uint8 to ImageNet-normalised float, on the torch side (the
loader hands uint8, a quarter of the bytes). Lives outside ``compass.data`` so that the models
need not load the native extension."""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "rgb_to_float"]

# ImageNet statistics, as the reference fine-tuning code normalises RGB.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def rgb_to_float(
    rgb: torch.Tensor,
    mean: Sequence[float] = IMAGENET_MEAN,
    std: Sequence[float] = IMAGENET_STD,
) -> torch.Tensor:
    """uint8 RGB ``[..., 3, SL, H, W]`` to normalised float32 (``(x / 255 - mean) / std``).

    Shape:
        rgb: (B, N, 3, SL, H, W) or any shape whose channel axis is -4.
    """
    view = (3, 1, 1, 1)
    m = torch.tensor(mean, dtype=torch.float32, device=rgb.device).view(view)
    s = torch.tensor(std, dtype=torch.float32, device=rgb.device).view(view)
    return (rgb.float() / 255.0 - m) / s
