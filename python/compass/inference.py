"""What a trained encoder's input must be, and features from one's own frames.

An encoder takes float32 ``(B, C, T, H, W)`` prepared as its training prepared it: RGB as
``(x / 255 - mean) / std`` with ImageNet's statistics; depth in metres clamped at the run's
``depth_max`` and multiplied by its ``depth_scale``; optical flow in output pixels (u right, v
down) multiplied by its ``flow_scale``. :class:`InputContract` holds these for one encoder (a
loaded encoder carries it as ``encoder.contract``, from its checkpoint's settings), and
:func:`encode` applies it::

    from compass import encode, load_encoder
    encoder, _ = load_encoder("runs/pretrain", "rgb")
    features = encode(encoder, frames)   # frames: uint8 (B, T, H, W, 3) -> (B, num_features)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from compass.linear_probe import encode as encode_pooled
from compass.models.encoders import MODALITY_CHANNELS
from compass.utils.images import IMAGENET_MEAN, IMAGENET_STD, rgb_to_float

__all__ = ["LAYOUT", "VO_FLOW_SCALE", "InputContract", "contract_of", "encode"]

LAYOUT = "float32 [batch, channels, time, height, width]"
# Visual odometry's flow scale (PWC-Net's): its flow encoders see flow x0.05.
VO_FLOW_SCALE = 0.05


@dataclass(frozen=True)
class InputContract:
    """What one encoder's input must be.

    Attributes:
        modality: ``rgb``, ``depth``, ``flow`` or ``seg``.
        num_features: Channels of the encoder's output (the pooled feature's length).
        size: (H, W) the encoder was trained at (None: not recorded); other sizes run, but the
            features are those of another scale.
        depth_scale, depth_max: Depth's multiplier and its clamp in metres before it (None: none).
        flow_scale: Flow's multiplier (0.05 gives PWC-Net's scale).
    """

    modality: str
    num_features: int
    size: tuple[int, int] | None = None
    depth_scale: float = 1.0
    depth_max: float | None = None
    flow_scale: float = 1.0

    @property
    def channels(self) -> int:
        return MODALITY_CHANNELS[self.modality]

    @classmethod
    def from_loader(cls, modality: str, num_features: int, loader: dict[str, Any] | None) -> InputContract:
        """The contract of an encoder trained with the loader settings `loader` (a run's
        ``config.json`` ``data.loader``; None or missing keys: the loader's defaults)."""
        loader = loader or {}
        size = loader.get("size")
        depth_max = loader.get("depth_max")
        return cls(modality, num_features, (int(size[0]), int(size[1])) if size else None,
                   float(loader.get("depth_scale", 1.0)), None if depth_max is None else float(depth_max),
                   float(loader.get("flow_scale", 1.0)))

    def normalisation(self) -> str:
        """How a frame becomes the input, in words (also an exported model's metadata)."""
        if self.modality == "rgb":
            return (f"RGB in [0, 1] (uint8 / 255), then (x - mean) / std per channel with mean {list(IMAGENET_MEAN)}, "
                    f"std {list(IMAGENET_STD)}")
        if self.modality == "depth":
            clamp = f"clamped at {self.depth_max} m, " if self.depth_max is not None else ""
            return f"depth in metres, {clamp}times {self.depth_scale}"
        if self.modality == "flow":
            return f"optical flow in output pixels (u right, v down) times {self.flow_scale}"
        return f"{self.modality} as the training loader gives it"

    def prepare(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        """The encoder's input from frames in their natural layout: RGB uint8 ``(B, T, H, W, 3)``,
        depth in metres ``(B, T, H, W)``, flow in pixels ``(B, T, H, W, 2)`` (one clip may leave
        out B). A float tensor already ``(B, C, T, H, W)`` is taken as prepared.

        Raises:
            ValueError: Frames of another shape than the modality's.
        """
        x = torch.as_tensor(frames)
        if x.is_floating_point() and x.dim() == 5 and x.shape[1] == self.channels:
            return x.float()
        if self.modality == "depth":
            if x.dim() == 3:
                x = x[None]
            if x.dim() != 4:
                raise ValueError(f"depth frames must be (B, T, H, W) in metres, got shape {tuple(x.shape)}")
            d = x.float()
            if self.depth_max is not None:
                d = d.clamp(max=self.depth_max)
            return (d * self.depth_scale)[:, None]
        if x.dim() == 4:
            x = x[None]
        if x.dim() != 5 or x.shape[-1] != self.channels:
            raise ValueError(f"{self.modality} frames must be (B, T, H, W, {self.channels}), got shape {tuple(x.shape)}")
        x = x.permute(0, 4, 1, 2, 3)  # (B, C, T, H, W)
        if self.modality == "rgb":
            if x.dtype != torch.uint8:
                raise ValueError("RGB frames must be uint8 (0-255); pass a prepared float (B, 3, T, H, W) otherwise")
            return rgb_to_float(x)
        if self.modality == "flow":
            return x.float() * self.flow_scale
        return x.float()


def contract_of(encoder: nn.Module) -> InputContract:
    """The input contract a loaded encoder carries.

    Raises:
        ValueError: It carries none (it was not loaded with :func:`compass.load_encoder`).
    """
    contract = getattr(encoder, "contract", None)
    if not isinstance(contract, InputContract):
        raise ValueError("this encoder carries no input contract: load it with compass.load_encoder")
    return contract


def encode(encoder: nn.Module, frames: np.ndarray | torch.Tensor, pooled: bool = True,
           device: str | torch.device | None = None, batch_size: int = 32) -> np.ndarray:
    """Features of `frames` (see :meth:`InputContract.prepare` for their layouts) from `encoder`
    (one :func:`compass.load_encoder` returned: it carries its contract), in evaluation mode and
    without gradients: ``(B, num_features)`` pooled over time and space, or the spatial map
    ``(B, num_features, T', H', W')``.

    Raises:
        ValueError: An encoder without a contract, or frames of the wrong shape.
    """
    x = contract_of(encoder).prepare(frames)
    dev = torch.device(device) if device is not None else next(encoder.parameters()).device
    batches = (x[i:i + batch_size] for i in range(0, len(x), batch_size))
    if pooled:  # the probes' feature extractor: eval mode, no gradients, mean over time and space
        return encode_pooled(encoder, batches, dev).astype(np.float32)
    encoder.eval()
    with torch.no_grad():
        return np.concatenate([encoder(b.to(dev)).float().cpu().numpy() for b in batches])
