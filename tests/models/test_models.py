"""Encoders, aggregator and heads against docs/reference.md, sections 1-2: shapes, parameter counts, key names."""

from __future__ import annotations

import math

import pytest
import torch

from compass.models import (
    BidirectionalConvGRU,
    ConvGRU,
    PredictionHead,
    ProjectionHead,
    Resnet2d3dEncoder,
    create_encoder,
    list_encoders,
)


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize(("modality", "params"), [("rgb", 14_057_536), ("depth", 14_051_264), ("flow", 14_054_400), ("seg", 14_051_264)])
def test_parameter_counts_at_full_width(modality: str, params: int) -> None:
    assert count(create_encoder("resnet18_2d3d", modality)) == params


def test_stage_counts_and_state_dict_keys() -> None:
    enc = create_encoder("resnet18_2d3d", "rgb")
    stages = {name: count(getattr(enc, name)) for name in ("conv1", "n1", "layer1", "layer2", "layer3", "layer4")}
    assert stages == {"conv1": 9408, "n1": 128, "layer1": 147_968, "layer2": 525_568, "layer3": 6_228_480, "layer4": 7_145_984}
    keys = enc.state_dict().keys()
    assert len(keys) == 120
    for k in ("conv1.weight", "n1.running_var", "layer1.0.conv1.weight", "layer2.0.n2.bias",
              "layer3.0.downsample.0.weight", "layer4.0.downsample.1.num_batches_tracked", "layer4.1.n2.weight"):
        assert k in keys, k
    assert not any("bn" in k or k.endswith(".bias") and "conv" in k for k in keys)
    buffers = sum(b.numel() for name, b in enc.named_buffers() if "running" in name)
    assert buffers == 7040


@pytest.mark.parametrize(
    ("shape", "out"),
    [((3, 1, 128, 128), (256, 1, 4, 4)), ((3, 5, 128, 128), (256, 2, 4, 4)), ((3, 8, 64, 64), (256, 2, 2, 2)),
     ((2, 1, 112, 160), (256, 1, 4, 5)), ((3, 2, 224, 224), (256, 1, 7, 7))],
)
def test_output_shapes(shape: tuple[int, ...], out: tuple[int, ...]) -> None:
    enc = create_encoder("resnet18_2d3d", {3: "rgb", 2: "flow"}[shape[0]]).eval()
    with torch.no_grad():
        y = enc(torch.randn(1, *shape))
    assert tuple(y.shape[1:]) == out


def test_last_block_has_no_relu_and_width_multiplier() -> None:
    enc = Resnet2d3dEncoder(3, width=0.25).eval()
    assert enc.feature_dim == 64
    with torch.no_grad():
        y = enc(torch.randn(2, 3, 4, 64, 64))
    assert y.shape == (2, 64, 1, 2, 2) and (y < 0).any()  # signed output
    enc.train()
    enc(torch.randn(2, 3, 4, 32, 32)).square().mean().backward()
    assert all(p.grad is not None for p in enc.parameters())
    assert list_encoders() == ["resnet18_2d3d"]
    with pytest.raises(ValueError, match="modality"):
        create_encoder("resnet18_2d3d", "lidar")
    with pytest.raises(ValueError, match="encoder"):
        create_encoder("vit", "rgb")


def test_pretrained_weights_load_from_safetensors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from safetensors.torch import save_file

    enc = create_encoder("resnet18_2d3d", "depth", width=0.25)
    state = {k: v.contiguous() for k, v in enc.state_dict().items()}
    save_file(state, str(tmp_path / "e.safetensors"))
    again = create_encoder("resnet18_2d3d", "depth", pretrained=tmp_path / "e.safetensors", width=0.25)
    for k, v in again.state_dict().items():
        assert torch.equal(v, state[k])


def test_convgru_matches_spec() -> None:
    gru = ConvGRU(256, 256, kernel_size=1, num_layers=1, dropout=0.1)
    assert count(gru) == 393_984
    keys = set(gru.state_dict())
    assert "ConvGRUCell_00.reset_gate.weight" in keys and "cell_list.0.out_gate.bias" in keys
    assert len(keys) == 12
    out, last = gru.eval()(torch.randn(2, 3, 256, 4, 4))
    assert out.shape == (2, 3, 256, 4, 4) and last.shape == (2, 1, 256, 4, 4)
    assert out.abs().max() <= 1  # tanh-bounded state
    # Kernel 1: each cell of the grid is its own GRU.
    x = torch.randn(1, 2, 256, 3, 3)
    y = x.clone()
    y[..., 0, 0] += 5
    a, b = gru(x)[0], gru(y)[0]
    assert torch.allclose(a[..., 1:, 1:], b[..., 1:, 1:]) and not torch.allclose(a[..., 0, 0], b[..., 0, 0])


def test_bidirectional_is_two_gru_on_reversed_time() -> None:
    bi = BidirectionalConvGRU(8, 8).eval()
    x = torch.randn(1, 4, 8, 2, 2)
    f, b = bi(x)
    assert torch.allclose(b, bi.agg_b(torch.flip(x, [1]))[1][:, -1])
    assert torch.allclose(f, bi.agg_f(x)[1][:, -1])


def test_heads() -> None:
    p = PredictionHead(256)
    assert count(p) == 131_584
    assert p(torch.randn(2, 3, 256, 4, 4)).shape == (2, 3, 256, 4, 4)
    f = ProjectionHead(256, 128, hidden=256)
    assert f(torch.randn(5, 256, 4, 4)).shape == (5, 128, 4, 4)
    assert count(ProjectionHead(256, 256)) == 256 * 256 + 256
    assert math.isfinite(float(f(torch.randn(1, 256, 1, 1)).detach().sum()))


def test_the_models_do_not_load_the_data_package_or_the_extension() -> None:
    import subprocess
    import sys

    code = "import sys, compass.models.graph, compass.methods; print('compass.data' in sys.modules, 'compass._loader' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]
