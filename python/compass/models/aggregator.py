"""The aggregator G: a convolutional GRU (docs/reference.md, section 2), as DPC/MemDPC define it.

Kernel 1 (a per-cell GRU), hidden 256, one layer, dropout 0.1 on the state carried to the next
step. "Bidirectional" in COMPASS means two independent GRUs, one on the sequence and one on
its time reversal (:class:`BidirectionalConvGRU`). The state dict registers each cell twice,
as the reference (``ConvGRUCell_00.*`` and ``cell_list.0.*``), so reference weights load
strictly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["BidirectionalConvGRU", "ConvGRU", "ConvGRUCell"]


class ConvGRUCell(nn.Module):
    """One ConvGRU step: z = sigma(W_u [x, h]), r = sigma(W_r [x, h]),
    h~ = tanh(W_o [x, r * h]), h' = (1 - z) h + z h~.

    Shape:
        x: (B, C_in, h, w); hidden: (B, C_h, h, w) or None (zeros on x's device).
    """

    def __init__(self, input_size: int, hidden_size: int, kernel_size: int = 1) -> None:
        super().__init__()
        self.hidden_size = hidden_size
        pad = kernel_size // 2
        self.reset_gate = nn.Conv2d(input_size + hidden_size, hidden_size, kernel_size, padding=pad)
        self.update_gate = nn.Conv2d(input_size + hidden_size, hidden_size, kernel_size, padding=pad)
        self.out_gate = nn.Conv2d(input_size + hidden_size, hidden_size, kernel_size, padding=pad)
        for gate in (self.reset_gate, self.update_gate, self.out_gate):
            nn.init.orthogonal_(gate.weight)
            nn.init.zeros_(gate.bias)  # type: ignore[arg-type]  # the gates have biases

    def forward(self, x: torch.Tensor, hidden: torch.Tensor | None) -> torch.Tensor:
        if hidden is None:
            b, _, h, w = x.shape
            hidden = x.new_zeros(b, self.hidden_size, h, w)
        if self.out_gate.kernel_size == (1, 1):
            return self._pointwise(x, hidden)
        combined = torch.cat([x, hidden], dim=1)
        update = torch.sigmoid(self.update_gate(combined))
        reset = torch.sigmoid(self.reset_gate(combined))
        candidate = torch.tanh(self.out_gate(torch.cat([x, hidden * reset], dim=1)))
        return hidden * (1 - update) + candidate * update

    def _pointwise(self, x: torch.Tensor, hidden: torch.Tensor) -> torch.Tensor:
        """The step for kernel 1, as matmuls over channels (channels last; both gates of the
        combined input in one): the same arithmetic as the 1x1 convolutions. On the maps the
        GRU sees (2x2 for 64x64 input) a convolution call costs oneDNN far more than its
        arithmetic, and more again with a second thread: 54 such calls were a fifth of the
        pretraining step's convolution time at two threads."""
        xl, hl = x.movedim(1, -1), hidden.movedim(1, -1)
        u, r, o = self.update_gate, self.reset_gate, self.out_gate
        gates = F.linear(torch.cat([xl, hl], dim=-1), torch.cat([u.weight, r.weight]).flatten(1),
                         torch.cat([u.bias, r.bias]))  # type: ignore[list-item]  # the gates have biases
        update, reset = torch.sigmoid(gates).chunk(2, dim=-1)
        candidate = torch.tanh(F.linear(torch.cat([xl, hl * reset], dim=-1), o.weight.flatten(1), o.bias))
        return (hl * (1 - update) + candidate * update).movedim(-1, 1)


class ConvGRU(nn.Module):
    """A stack of ConvGRU cells over time.

    Shape:
        x: (B, T, C, h, w) (time second) -> outputs (B, T, C_h, h, w) of the last layer, and
        the last hidden state of every layer (B, L, C_h, h, w).
    """

    def __init__(self, input_size: int = 256, hidden_size: int = 256, kernel_size: int = 1,
                 num_layers: int = 1, dropout: float = 0.1) -> None:
        super().__init__()
        cells = []
        for i in range(num_layers):
            cell = ConvGRUCell(input_size if i == 0 else hidden_size, hidden_size, kernel_size)
            # Registered under both names, as the reference code does (its checkpoints hold both).
            setattr(self, f"ConvGRUCell_{i:02d}", cell)
            cells.append(cell)
        self.cell_list = nn.ModuleList(cells)
        self.dropout = nn.Dropout(dropout)
        self.num_layers = num_layers

    def forward(self, x: torch.Tensor, hidden: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        seq = x
        last = []
        for layer, cell in enumerate(self.cell_list):
            h = None if hidden is None else hidden[:, layer]
            outputs = []
            for t in range(seq.shape[1]):
                h = cell(seq[:, t], h)
                h = self.dropout(h)  # the dropped-out state is the one carried on
                outputs.append(h)
            seq = torch.stack(outputs, dim=1)
            last.append(seq[:, -1])
        return seq, torch.stack(last, dim=1)


class BidirectionalConvGRU(nn.Module):
    """Two independent ConvGRUs: `agg_f` on the sequence, `agg_b` on its time reversal.

    Shape:
        x: (B, T, C, h, w) -> (forward last state, backward last state), each (B, C_h, h, w).
    """

    def __init__(self, input_size: int = 256, hidden_size: int = 256, dropout: float = 0.1) -> None:
        super().__init__()
        self.agg_f = ConvGRU(input_size, hidden_size, 1, 1, dropout)
        self.agg_b = ConvGRU(input_size, hidden_size, 1, 1, dropout)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, hf = self.agg_f(x)
        _, hb = self.agg_b(torch.flip(x, dims=[1]))
        return hf[:, -1], hb[:, -1]
