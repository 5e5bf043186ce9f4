"""``compass.models.conv.Conv3d``: ``nn.Conv3d`` computed as a 2-D convolution on a single
frame, held to ``nn.Conv3d`` itself (float64, so any difference is a wrong slice or fold, not
rounding) on every kernel, stride and layout the encoders use and a few they do not."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from compass.models.conv import Conv3d
from compass.models.encoders import Resnet2d3dEncoder

CASES = [
    # (kernel, stride, padding, frames)
    ((1, 7, 7), (1, 2, 2), (0, 3, 3), 1),  # the stem
    ((1, 7, 7), (1, 2, 2), (0, 3, 3), 5),
    ((1, 3, 3), (1, 1, 1), (0, 1, 1), 3),  # stages 1-2
    ((1, 3, 3), (1, 2, 2), (0, 1, 1), 1),
    ((3, 3, 3), (1, 1, 1), (1, 1, 1), 1),  # stages 3-4 on one frame: the middle slice
    ((3, 3, 3), (2, 2, 2), (1, 1, 1), 1),
    ((3, 3, 3), (1, 1, 1), (1, 1, 1), 4),  # ... on several: a 3-D convolution
    ((1, 1, 1), (2, 2, 2), (0, 0, 0), 1),  # a 3-D stage's shortcut
    ((1, 1, 1), (2, 2, 2), (0, 0, 0), 5),  # ... with a temporal stride over several frames
    ((3, 3, 3), (1, 1, 1), (0, 1, 1), 3),  # no temporal padding: a 3-D convolution
    ((2, 3, 3), (1, 1, 1), (1, 1, 1), 1),  # an even kernel on one frame: two slices meet it
]


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize(("kernel", "stride", "padding", "frames"), CASES)
def test_the_same_outputs_and_gradients_as_nn_conv3d(kernel: tuple[int, int, int], stride: tuple[int, int, int],
                                                     padding: tuple[int, int, int], frames: int,
                                                     channels_last: bool) -> None:
    torch.manual_seed(0)
    ref = nn.Conv3d(3, 4, kernel, stride=stride, padding=padding, bias=True).double()
    conv = Conv3d(3, 4, kernel, stride=stride, padding=padding, bias=True).double()
    conv.load_state_dict(ref.state_dict())
    x = torch.randn(2, 3, frames, 9, 10, dtype=torch.float64)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
        ref.to(memory_format=torch.channels_last_3d)
        conv.to(memory_format=torch.channels_last_3d)
    xr, xc = x.clone().requires_grad_(), x.clone().requires_grad_()
    yr, yc = ref(xr), conv(xc)
    assert yc.shape == yr.shape
    torch.testing.assert_close(yc, yr, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(yr)
    yr.backward(g)
    yc.backward(g)
    torch.testing.assert_close(xc.grad, xr.grad, rtol=1e-12, atol=1e-12)
    for name, p in conv.named_parameters():
        torch.testing.assert_close(p.grad, dict(ref.named_parameters())[name].grad, rtol=1e-12, atol=1e-12)


def test_the_two_dimensional_path_is_taken_where_it_should_be() -> None:
    """On one frame no 3-D convolution runs (checked by making it fail); on several it does."""
    class No3d(Conv3d):
        def _conv_forward(self, *args: object) -> torch.Tensor:  # nn.Conv3d's 3-D call
            raise AssertionError("a 3-D convolution ran")

    No3d(3, 4, 3, padding=1)(torch.randn(1, 3, 1, 8, 8))
    No3d(3, 4, (1, 3, 3), stride=(2, 2, 2), padding=(0, 1, 1))(torch.randn(1, 3, 1, 8, 8))
    for conv in (No3d(3, 4, 3, padding=1), No3d(3, 4, (1, 3, 3), padding=(0, 1, 1))):
        with pytest.raises(AssertionError, match="a 3-D convolution ran"):
            conv(torch.randn(1, 3, 4, 8, 8))


def test_the_encoder_is_the_nn_conv3d_encoder() -> None:
    """The whole encoder with its convolutions as ``nn.Conv3d`` and as :class:`Conv3d`: the same
    state dict and, on one frame and on five, the same features (float64)."""
    torch.manual_seed(0)
    enc = Resnet2d3dEncoder(2, width=0.125).double().train()
    plain = Resnet2d3dEncoder(2, width=0.125).double().train()
    for m in plain.modules():
        if isinstance(m, Conv3d):
            m.__class__ = nn.Conv3d  # the same parameters, nn.Conv3d's forward
    plain.load_state_dict(enc.state_dict())
    assert list(enc.state_dict()) == list(plain.state_dict())
    for frames in (1, 5):
        x = torch.randn(2, 2, frames, 32, 32, dtype=torch.float64)
        torch.testing.assert_close(enc(x), plain(x), rtol=1e-10, atol=1e-10)


def test_the_kernel_1_gru_step_is_its_convolutions() -> None:
    """The ConvGRU cell's matmul step for kernel 1 against the same cell through its 1x1
    convolutions (float64), outputs and every gradient."""
    from compass.models.aggregator import ConvGRUCell

    torch.manual_seed(0)
    cell = ConvGRUCell(6, 5, kernel_size=1).double()
    x = torch.randn(3, 6, 2, 2, dtype=torch.float64, requires_grad=True)
    h = torch.randn(3, 5, 2, 2, dtype=torch.float64, requires_grad=True)

    def by_convolutions(x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        combined = torch.cat([x, h], dim=1)
        update = torch.sigmoid(cell.update_gate(combined))
        reset = torch.sigmoid(cell.reset_gate(combined))
        candidate = torch.tanh(cell.out_gate(torch.cat([x, h * reset], dim=1)))
        return h * (1 - update) + candidate * update

    fast, slow = cell(x, h), by_convolutions(x, h)
    torch.testing.assert_close(fast, slow, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(fast)
    grads = [torch.autograd.grad(y, [x, h, *cell.parameters()], g) for y in (fast, slow)]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)

