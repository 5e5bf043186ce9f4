"""Linear probes on frozen features: what a fixed encoder's features hold for a task.

The protocol, the same for every encoder (pretrained, random, supervised):

1. Batch-norm statistics from the task's training images: every batch-norm layer's running
   mean and variance are reset and re-estimated (a cumulative average) over the training clips
   in training mode, without gradients. Pretrained encoders carry statistics of their
   pretraining data, random ones the identity; re-estimating both on the same images compares
   features, not normalisations.
2. Features: the encoder's output averaged over time and space, in evaluation mode.
3. A ridge regression from standardised features to the targets (closed form, one SVD a fit),
   :func:`fit_ridge_grouped`: the penalty chosen by leave-one-group-out (one group a training
   track) over :data:`WIDE_RIDGES`, the predictions clipped to the labels' range; the test clips
   are scored once, with the chosen penalty. A head at the grid's top predicts the training
   mean, which scores well wherever the features shift; clipping and a penalty chosen on
   held-out training tracks keep a probe from being rewarded for extrapolating.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

__all__ = ["RIDGES", "WIDE_RIDGES", "RidgeProbe", "encode", "fit_ridge_grouped", "fit_ridge_loo", "recalibrate_batch_norm"]

# The online probes' penalties (on standardised features): a fixed penalty overfits a few dozen
# samples and underfits thousands.
RIDGES = tuple(10.0 ** k for k in range(-2, 6))
# Half-decades from 1e-3 to 1e8: wide enough that a choice at either edge is rare.
WIDE_RIDGES = tuple(10.0 ** (k / 2) for k in range(-6, 17))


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
    low: float = -np.inf  # predictions are clipped to [low, high]
    high: float = np.inf
    at_edge: bool = False  # the penalty chosen is the grid's first or last

    def predict(self, features: np.ndarray) -> np.ndarray:
        return np.asarray(np.clip(((features - self.mean) / self.scale) @ self.weights + self.bias, self.low, self.high))


def _decomposed(train_f: np.ndarray, train_y: np.ndarray) -> tuple[np.ndarray, ...]:
    """Standardisation (mean, scale), bias, the SVD of the standardised features (u, s, vt) and
    u'(y - bias): every ridge head of these clips, at any penalty, follows from them."""
    mean, scale = train_f.mean(axis=0), train_f.std(axis=0) + 1e-6
    bias = train_y.mean(axis=0)
    u, sv, vt = np.linalg.svd((train_f - mean) / scale, full_matrices=False)
    return mean, scale, bias, u, sv, vt, u.T @ (train_y - bias)


def _weights(sv: np.ndarray, vt: np.ndarray, uty: np.ndarray, lam: float) -> np.ndarray:
    return np.asarray(vt.T @ ((sv / (sv**2 + lam))[:, None] * uty))


def _ridge_path(train_f: np.ndarray, train_y: np.ndarray,
                ridges: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """Standardisation, bias and the weights at every penalty of `ridges` (one SVD)."""
    mean, scale, bias, _, sv, vt, uty = _decomposed(train_f, train_y)
    return mean, scale, bias, [_weights(sv, vt, uty, lam) for lam in ridges]


def fit_ridge_loo(train_f: np.ndarray, train_y: np.ndarray, ridges: Sequence[float] = RIDGES) -> RidgeProbe:
    """The ridge head from `train_f` to `train_y`, its penalty the one of `ridges` with the least
    leave-one-clip-out squared error (closed form, from the hat matrix's diagonal); unclipped.
    The online probes' fit, where clips of one trajectory are the fit part's and nothing else."""
    mean, scale, bias, u, sv, vt, uty = _decomposed(train_f, train_y)
    yc = train_y - bias
    best: tuple[float, int] | None = None
    for i, lam in enumerate(ridges):
        shrink = sv**2 / (sv**2 + lam)
        fitted = u @ (shrink[:, None] * uty)
        leverage = np.clip((u**2) @ shrink, 0.0, 1.0 - 1e-9)  # diagonal of the hat matrix
        loo = float((((yc - fitted) / (1.0 - leverage)[:, None]) ** 2).mean())
        if best is None or loo < best[0]:
            best = (loo, i)
    assert best is not None
    loo, i = best
    return RidgeProbe(mean, scale, _weights(sv, vt, uty, ridges[i]), bias, float(ridges[i]), loo,
                      at_edge=i in (0, len(ridges) - 1))


def fit_ridge_grouped(train_f: np.ndarray, train_y: np.ndarray, groups: np.ndarray,
                      error: Callable[[np.ndarray, np.ndarray], float], label_range: tuple[float, float],
                      ridges: Sequence[float] = WIDE_RIDGES) -> RidgeProbe:
    """The ridge head from `train_f` to `train_y`, its penalty chosen by leave-one-group-out:
    for each penalty, every group (a training track) is predicted by a head fitted on the
    others, and the penalty with the least `error` over all the held-out predictions wins; the
    head is then refitted on every clip. Predictions are clipped to `label_range`. Only training
    clips are arguments: no validation or test clip can reach the choice.

    Raises:
        ValueError: Fewer than two groups.
    """
    groups = np.asarray(groups)
    names = np.unique(groups)
    if len(names) < 2:
        raise ValueError(f"leave-one-group-out needs at least two groups (training tracks), got {len(names)}")
    low, high = label_range
    held = np.zeros((len(ridges), *train_y.shape))
    for g in names:
        out = groups == g
        mean, scale, bias, ws = _ridge_path(train_f[~out], train_y[~out], ridges)
        a = (train_f[out] - mean) / scale
        for i, w in enumerate(ws):
            held[i][out] = np.clip(a @ w + bias, low, high)
    errors = [float(error(held[i], train_y)) for i in range(len(ridges))]
    best = int(np.argmin(errors))
    mean, scale, bias, ws = _ridge_path(train_f, train_y, [ridges[best]])
    return RidgeProbe(mean, scale, ws[0], bias, float(ridges[best]), errors[best], float(low), float(high),
                      best in (0, len(ridges) - 1))
