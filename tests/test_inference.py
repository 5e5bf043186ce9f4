"""An encoder's input contract and compass.encode: frames in their natural layout become the input
training gave the encoder (ImageNet-normalised RGB, depth clamped and scaled, flow scaled), and
features come out pooled or spatial."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from compass import InputContract, encode, load_encoder
from compass.utils.images import rgb_to_float


def test_rgb_frames_become_the_normalised_input_and_pooled_features() -> None:
    torch.manual_seed(0)
    encoder, _ = load_encoder(None, "rgb", 0.125)
    assert encoder.contract == InputContract("rgb", encoder.feature_dim)  # a random encoder: the defaults
    frames = torch.randint(0, 256, (3, 2, 16, 16, 3), dtype=torch.uint8)
    expected = encoder.eval()(rgb_to_float(frames.permute(0, 4, 1, 2, 3))).mean(dim=(2, 3, 4))
    got = encode(encoder, frames.numpy())
    assert got.shape == (3, encoder.feature_dim) and np.allclose(got, expected.detach().numpy(), atol=1e-6)
    assert encode(encoder, frames[0]).shape == (1, encoder.feature_dim)  # one clip without B
    assert encode(encoder, frames, pooled=False).ndim == 5
    with pytest.raises(ValueError, match="uint8"):
        encode(encoder, frames.float())  # float frames in the natural layout: ambiguous scale, refused


def test_depth_is_clamped_then_scaled_and_flow_scaled_as_the_loader_does() -> None:
    depth = InputContract.from_loader("depth", 64, {"depth_max": 100.0, "depth_scale": 0.1, "size": [64, 64]})
    x = depth.prepare(torch.tensor([[[[5.0, 1e4]]]]))  # (B, T, H, W) metres
    assert x.shape == (1, 1, 1, 1, 2) and torch.allclose(x.flatten(), torch.tensor([0.5, 10.0]))
    assert depth.size == (64, 64) and "clamped at 100.0 m" in depth.normalisation()
    flow = InputContract.from_loader("flow", 64, {"flow_scale": 0.05})
    y = flow.prepare(torch.ones(2, 1, 4, 4, 2))
    assert y.shape == (2, 2, 1, 4, 4) and torch.allclose(y, torch.full_like(y, 0.05))
    with pytest.raises(ValueError, match=r"\(B, T, H, W, 2\)"):
        flow.prepare(torch.ones(2, 1, 4, 4, 3))


def test_an_encoder_without_a_contract_is_refused() -> None:
    from compass.models.encoders import create_encoder

    with pytest.raises(ValueError, match="load it with compass.load_encoder"):
        encode(create_encoder("resnet18_2d3d", "rgb", width=0.125), np.zeros((1, 1, 8, 8, 3), np.uint8))
