"""Heads: the prediction head P (docs/reference.md, section 2) and the projection heads F_s,
F_m (which neither the paper nor the released code specifies), 1x1 convolutions that keep the
spatial grid so that contrasts can stay per cell; and the fine-tuning tasks' regression model
(an encoder and an MLP head on its pooled features).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["PredictionHead", "ProjectionHead", "RegressionModel"]


def _fold(x: torch.Tensor) -> tuple[torch.Tensor, tuple[int, ...]]:
    """(..., C, h, w) -> (N, C, h, w) and the leading shape to restore."""
    lead = tuple(x.shape[:-3])
    return x.reshape(-1, *x.shape[-3:]), lead


class PredictionHead(nn.Module):
    """P: 1x1 conv, ReLU, 1x1 conv (DPC's "two-layer CNN"; 131,584 parameters at 256).

    Shape:
        x: (..., C, h, w) -> (..., C, h, w).
    """

    def __init__(self, dim: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(dim, dim, 1), nn.ReLU(inplace=True), nn.Conv2d(dim, dim, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        flat, lead = _fold(x)
        out: torch.Tensor = self.net(flat)
        return out.reshape(*lead, *out.shape[1:])


class ProjectionHead(nn.Module):
    """F_s or F_m: a 1x1-conv projection into a latent space, shared by every modality that
    maps there (the paper's shaded modules).

    Args:
        dim: Input channels (the encoder's feature size).
        out_dim: Output channels.
        hidden: With a hidden size, two layers with a ReLU between; else one layer.

    Shape:
        x: (..., dim, h, w) -> (..., out_dim, h, w).
    """

    def __init__(self, dim: int = 256, out_dim: int = 256, hidden: int | None = None) -> None:
        super().__init__()
        layers: list[nn.Module] = (
            [nn.Conv2d(dim, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, out_dim, 1)]
            if hidden
            else [nn.Conv2d(dim, out_dim, 1)]
        )
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        flat, lead = _fold(x)
        out: torch.Tensor = self.net(flat)
        return out.reshape(*lead, *out.shape[1:])


class RegressionModel(nn.Module):
    """Encoder -> mean over (T, H, W) -> Linear(D, 128) -> ReLU -> Linear(128, outputs)
    (the reference's MLP head; orthogonal init, gain 0.1)."""

    def __init__(self, encoder: nn.Module, outputs: int) -> None:
        super().__init__()
        self.encoder = encoder
        dim = int(getattr(encoder, "feature_dim"))
        self.head = nn.Sequential(nn.Linear(dim, 128), nn.ReLU(inplace=True), nn.Linear(128, outputs))
        for m in self.head:
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight, gain=0.1)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        features = self.encoder(x).mean(dim=(2, 3, 4))  # (B, D)
        out: torch.Tensor = self.head(features)
        return out
