"""Linear probes on frozen features: what a fixed encoder's features hold for a task.

The protocol, the same for every encoder (pretrained, random, supervised):

1. Batch-norm statistics from the task's training images: every batch-norm layer's running
   mean and variance are reset and re-estimated (a cumulative average) over the training clips
   in training mode, without gradients. Pretrained encoders carry statistics of their
   pretraining data, random ones the identity; re-estimating both on the same images compares
   features, not normalisations.
2. Features: the encoder's output averaged over time and space, in evaluation mode.
3. A ridge regression from standardised features to the targets (closed form, one SVD), its
   penalty chosen among :data:`RIDGES` by the task's metric on the validation clips; the test
   clips are scored once, with the chosen penalty.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

__all__ = ["RIDGES", "RidgeProbe", "encode", "fit_ridge", "recalibrate_batch_norm"]

# Penalties tried on standardised features (a few hundred dimensions; tens to thousands of clips).
RIDGES = tuple(10.0**k for k in range(-2, 6))


def recalibrate_batch_norm(encoder: nn.Module, inputs: Iterable[torch.Tensor], device: torch.device) -> int:
    """Re-estimates every batch-norm layer's statistics of `encoder` from `inputs` (batches of
    its input), leaves it in evaluation mode and returns the number of layers.

    Raises:
        ValueError: `inputs` gave no batch.
    """
    layers = [m for m in encoder.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in layers]
    for m in layers:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average over every batch, not an exponential one
    encoder.train()
    seen = 0
    with torch.no_grad():
        for x in inputs:
            encoder(x.to(device))
            seen += 1
    for m, momentum in zip(layers, saved):
        m.momentum = momentum
    encoder.eval()
    if seen == 0:
        raise ValueError("no batch to estimate the batch-norm statistics from")
    return len(layers)


def encode(encoder: nn.Module, inputs: Iterable[torch.Tensor], device: torch.device) -> np.ndarray:
    """Features (N, D) of every input clip: the encoder's output averaged over time and space,
    in evaluation mode and without gradients, in the inputs' order."""
    encoder.eval()
    out = []
    with torch.no_grad():
        for x in inputs:
            out.append(encoder(x.to(device)).float().mean(dim=(2, 3, 4)).cpu().numpy())
    return np.concatenate(out).astype(np.float64)


@dataclass(frozen=True)
class RidgeProbe:
    """A fitted ridge head: standardisation, weights, and the penalty validation chose."""

    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: np.ndarray
    penalty: float
    val_error: float

    def predict(self, features: np.ndarray) -> np.ndarray:
        return np.asarray(((features - self.mean) / self.scale) @ self.weights + self.bias)


def fit_ridge(train_f: np.ndarray, train_y: np.ndarray, val_f: np.ndarray, val_y: np.ndarray,
              error: Callable[[np.ndarray, np.ndarray], float], ridges: Sequence[float] = RIDGES) -> RidgeProbe:
    """The ridge head from `train_f` to `train_y` whose penalty gives the least `error(pred,
    target)` on the validation clips (the test clips are not an argument: nothing here can see
    them)."""
    mean, scale = train_f.mean(axis=0), train_f.std(axis=0) + 1e-6
    a = (train_f - mean) / scale
    bias = train_y.mean(axis=0)
    u, sv, vt = np.linalg.svd(a, full_matrices=False)
    uty = u.T @ (train_y - bias)
    best: RidgeProbe | None = None
    for lam in ridges:
        w = vt.T @ ((sv / (sv**2 + lam))[:, None] * uty)
        probe = RidgeProbe(mean, scale, w, bias, float(lam), 0.0)
        err = float(error(probe.predict(val_f), val_y))
        if best is None or err < best.val_error:
            best = RidgeProbe(mean, scale, w, bias, float(lam), err)
    assert best is not None
    return best
