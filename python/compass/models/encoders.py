"""Modality encoders E_i: the 2D/3D ResNet-18 of DPC/MemDPC that COMPASS uses (docs/reference.md, section 1).

Stem and stages 1-2 are 2-D (temporal kernel and stride 1), stages 3-4 are 3-D; the last stage
is 256 wide (not ResNet's 512); no biases; **no ReLU after the very last block**, so features
are signed (contrastive targets use them as they are, the aggregator a ReLU'd copy). Parameter
names match the reference checkpoint (``conv1``, ``n1``, ``layerK.J.conv1``, ``layerK.J.n1``,
``layerK.0.downsample.0/1``), so its weights load strictly. Output: ``[B, 256, ceil(T/4),
ceil(H/32), ceil(W/32)]`` for input ``[B, C, T, H, W]`` (channels before time).

The convolutions are :class:`compass.models.conv.Conv3d`: ``nn.Conv3d``, computed as a 2-D
convolution when the input is a single frame (pretraining's ``block_len`` 1).

Registry in the manner of timm: :func:`create_encoder` and :func:`list_encoders`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from compass.models.conv import Conv3d

__all__ = ["MODALITY_CHANNELS", "Resnet2d3dEncoder", "create_encoder", "list_encoders"]

# Input channels per modality (docs/reference.md, section 1).
MODALITY_CHANNELS = {"rgb": 3, "depth": 1, "seg": 1, "flow": 2, "gray": 1}


def _conv(cin: int, cout: int, three_d: bool, stride: int) -> nn.Conv3d:
    if three_d:
        return Conv3d(cin, cout, kernel_size=3, stride=stride, padding=1, bias=False)
    return Conv3d(cin, cout, kernel_size=(1, 3, 3), stride=(1, stride, stride), padding=(0, 1, 1), bias=False)


class BasicBlock(nn.Module):
    """conv-norm-ReLU-conv-norm, plus the shortcut, then ReLU (unless `final_relu` is off).

    2-D blocks use (1, 3, 3) kernels and stride (1, s, s); 3-D blocks 3x3x3 and (s, s, s).
    """

    def __init__(self, cin: int, cout: int, three_d: bool, stride: int, final_relu: bool = True) -> None:
        super().__init__()
        self.conv1 = _conv(cin, cout, three_d, stride)
        self.n1 = nn.BatchNorm3d(cout)
        self.conv2 = _conv(cout, cout, three_d, 1)
        self.n2 = nn.BatchNorm3d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.final_relu = final_relu
        self.downsample: nn.Module | None = None
        if stride != 1 or cin != cout:
            s = (stride, stride, stride) if three_d else (1, stride, stride)
            self.downsample = nn.Sequential(Conv3d(cin, cout, kernel_size=1, stride=s, bias=False), nn.BatchNorm3d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out: torch.Tensor = self.relu(self.n1(self.conv1(x)))
        out = self.n2(self.conv2(out)) + identity
        return self.relu(out) if self.final_relu else out  # type: ignore[no-any-return]  # nn.Module calls are Any


class Resnet2d3dEncoder(nn.Module):
    """The 2D/3D ResNet-18 encoder of one modality.

    Args:
        in_channels: 3 for RGB, 1 for depth or segmentation, 2 for flow.
        width: Channel multiplier (1.0 is the paper's network; 0.25 suits a laptop CPU).

    Shape:
        x: (B, C, T, H, W) -> (B, feature_dim, ceil(T/4), ceil(H/32), ceil(W/32)).
    """

    def __init__(self, in_channels: int, width: float = 1.0) -> None:
        super().__init__()
        if in_channels < 1 or not width > 0:
            raise ValueError(f"need in_channels >= 1 and width > 0, got {in_channels}, {width}")
        c = [max(8, round(v * width)) for v in (64, 128, 256, 256)]
        self.feature_dim = c[3]
        self.conv1 = Conv3d(in_channels, c[0], kernel_size=(1, 7, 7), stride=(1, 2, 2), padding=(0, 3, 3), bias=False)
        self.n1 = nn.BatchNorm3d(c[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool3d(kernel_size=(1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1))
        self.layer1 = nn.Sequential(BasicBlock(c[0], c[0], False, 1), BasicBlock(c[0], c[0], False, 1))
        self.layer2 = nn.Sequential(BasicBlock(c[0], c[1], False, 2), BasicBlock(c[1], c[1], False, 1))
        self.layer3 = nn.Sequential(BasicBlock(c[1], c[2], True, 2), BasicBlock(c[2], c[2], True, 1))
        # The last block keeps its output signed: no ReLU (docs/reference.md, section 1).
        self.layer4 = nn.Sequential(BasicBlock(c[2], c[3], True, 2), BasicBlock(c[3], c[3], True, 1, final_relu=False))
        for m in self.modules():
            if isinstance(m, nn.Conv3d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm3d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.n1(self.conv1(x))))  # (B, 64, T, H/4, W/4)
        x = self.layer2(self.layer1(x))  # (B, 128, T, H/8, W/8)
        out: torch.Tensor = self.layer4(self.layer3(x))  # (B, 256, T/4, H/32, W/32)
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_features(x)


_REGISTRY: dict[str, Callable[[int, float], nn.Module]] = {
    "resnet18_2d3d": lambda channels, width: Resnet2d3dEncoder(channels, width),
}


def list_encoders() -> list[str]:
    """Names that :func:`create_encoder` accepts."""
    return sorted(_REGISTRY)


def create_encoder(
    name: str, modality: str, pretrained: str | Path | None = None, width: float = 1.0
) -> nn.Module:
    """An encoder for `modality` (its stem takes that modality's channels).

    Args:
        name: A name from :func:`list_encoders`.
        modality: ``rgb``, ``depth``, ``seg``, ``flow`` or ``gray``.
        pretrained: A state dict file (``.safetensors``, or a torch file loaded with
            ``weights_only=True``) whose keys are the encoder's.
        width: Channel multiplier.

    Raises:
        ValueError: For an unknown name or modality.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown encoder {name!r} (known: {', '.join(list_encoders())})")
    if modality not in MODALITY_CHANNELS:
        raise ValueError(f"unknown modality {modality!r} (known: {', '.join(MODALITY_CHANNELS)})")
    encoder = _REGISTRY[name](MODALITY_CHANNELS[modality], width)
    if pretrained is not None:
        path = Path(pretrained)
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
        encoder.load_state_dict(state)
    return encoder
