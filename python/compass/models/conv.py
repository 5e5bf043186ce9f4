"""A 3-D convolution computed as a 2-D one where its input is a single frame.

Pretraining feeds one frame a time step (``block_len`` 1), so every convolution of the encoders
sees a time axis of length 1: the 3x3x3 kernels of stages 3-4 see it padded by one zero on each
side, and two thirds of their multiply-adds meet the padding. oneDNN's 3-D kernels compute them
anyway, and run slower than its 2-D kernels on the same work (``benches/step_speed.py`` prints
each step's convolutions alone). :class:`Conv3d` is ``nn.Conv3d`` (same parameters, same state
dict, same result up to float rounding) that computes a single frame as the 2-D convolution of
the one temporal slice of its kernel that meets the frame (the other slices meet only padding:
their gradients are zero, as in the 3-D convolution), and everything else as ``nn.Conv3d``
does. (Folding several frames into the batch for a temporal kernel of 1 was measured too: no
faster for fine-tuning's five frames, 0.74x at one thread, so it is not done. The stem's
max-pooling folded the same way gained nothing measurable and breaks ties between equal
values otherwise than ``nn.MaxPool3d``, which moves bfloat16 gradients: it stays 3-D.)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Conv3d"]


class Conv3d(nn.Conv3d):
    """``nn.Conv3d``, computed as a 2-D convolution on a single frame (module docstring)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k = self._slice_meeting_one_frame(x)
        if k is None:
            return super().forward(x)
        y = F.conv2d(x.squeeze(2), self.weight[:, :, k], self.bias, self.stride[1:], self.padding[1:],
                     self.dilation[1:], self.groups)
        # unsqueeze gives the new axis the stride a channels-last tensor of that shape has
        # (H * W * C): batch norm's backward pass compares the strides of its input and its
        # gradient, even of a length-1 axis, and takes a path four times slower when they differ.
        return y.unsqueeze(2)

    def _slice_meeting_one_frame(self, x: torch.Tensor) -> int | None:
        """Where `x` is one frame and the output one frame too: the kernel's temporal slice that
        meets it; else None (a 3-D convolution)."""
        if self.padding_mode != "zeros" or isinstance(self.padding, str) or x.dim() != 5 or x.shape[2] != 1:
            return None
        kt, st, pt, dt = self.kernel_size[0], self.stride[0], self.padding[0], self.dilation[0]
        # The one output frame's window covers input times -pt + dt * j, j < kt: time 0 is j = pt / dt.
        if (2 * pt - dt * (kt - 1)) // st + 1 == 1 and pt % dt == 0 and pt // dt < kt:
            return pt // dt
        return None
