"""Contrastive objectives: InfoNCE with Eq. 1's negatives (other time steps, ``step_info_nce``)
and with dense per-cell positives, as DPC scores them (``dense_info_nce``).

In ``dense_info_nce`` a query row is one (clip, step, cell); its positive is the key of the same
clip, step and cell; every other key in the batch is a negative, except pairs of different clips that share a
moment (the loader's ``same_moment`` mask), which would be false negatives. Scores are raw dot
products by default (DPC: no normalisation, temperature 1); L2 normalisation and a temperature
are options (CMC-style baselines).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from compass.utils.dist import gather_with_grad, rank

__all__ = ["dense_info_nce", "info_nce", "same_moment_mask", "step_info_nce"]


def info_nce(
    query: torch.Tensor,
    key: torch.Tensor,
    positive: torch.Tensor,
    exclude: torch.Tensor | None = None,
    normalize: bool = False,
    temperature: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy of each query against all keys, its positive being `key[positive[i]]`.

    Args:
        query: (N, D).
        key: (M, D).
        positive: (N,) index of each query's positive key.
        exclude: (N, M) True where a key must not count as a negative (the positive itself is
            never excluded).
        normalize: L2-normalise queries and keys (cosine scores).
        temperature: Scores are divided by it.

    Returns:
        (mean loss, top-1 accuracy: how often the positive scores highest).

    Raises:
        ValueError: For a temperature that is not positive, or mismatched shapes.
    """
    if not temperature > 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    if query.ndim != 2 or key.ndim != 2 or query.shape[1] != key.shape[1] or positive.shape != (query.shape[0],):
        raise ValueError(f"shapes: query {tuple(query.shape)}, key {tuple(key.shape)}, positive {tuple(positive.shape)}")
    if normalize:
        query, key = F.normalize(query, dim=1), F.normalize(key, dim=1)
    scores = query @ key.t() / temperature  # (N, M)
    if exclude is not None:
        keep_positive = torch.zeros_like(exclude)
        keep_positive[torch.arange(len(positive)), positive] = True
        scores = scores.masked_fill(exclude & ~keep_positive, float("-inf"))
    loss = F.cross_entropy(scores, positive)
    accuracy = (scores.argmax(dim=1) == positive).float().mean()
    return loss, accuracy


def same_moment_mask(traj: torch.Tensor, start: torch.Tensor, span: int) -> torch.Tensor:
    """(B, B) True where two clips of one trajectory overlap in time (the loader's
    ``same_moment``, recomputed from metadata, e.g. after gathering clips from every rank)."""
    return (traj[:, None] == traj[None, :]) & ((start[:, None] - start[None, :]).abs() < span)


def dense_info_nce(
    pred: torch.Tensor,
    target: torch.Tensor,
    same_moment: torch.Tensor | None = None,
    normalize: bool = False,
    temperature: float = 1.0,
    gather: bool = False,
    other_clips_only: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """InfoNCE over every (clip, step, cell): DPC's score tensor [B, P, s, B, P, s] with the
    diagonal as positives.

    Args:
        pred: (B, P, D, h, w) predicted (or anchor) features.
        target: (B, P, D, h, w) features they must pick out.
        same_moment: (B, B) clips sharing a moment; their cross pairs are not negatives.
        gather: Under DDP, contrast against the keys of every rank (gathered with gradients).
            Clips of other ranks are other shards: with the default non-overlapping clip
            tiling none shares a moment with a local clip.
        other_clips_only: Negatives from other clips only: the other steps and cells of a
            query's own clip (adjacent frames, near-duplicates) are not negatives, as CMC draws
            its negatives from other moments.

    Returns:
        (mean loss, top-1 accuracy).
    """
    if pred.shape != target.shape or pred.ndim != 5:
        raise ValueError(f"pred and target must both be (B, P, D, h, w), got {tuple(pred.shape)}, {tuple(target.shape)}")
    b, p, d, h, w = pred.shape
    # (B, P, D, h, w) -> (B * P * h * w, D), rows ordered by clip, then step, then cell.
    q = pred.permute(0, 1, 3, 4, 2).reshape(-1, d)
    k = target.permute(0, 1, 3, 4, 2).reshape(-1, d)
    n = q.shape[0]
    offset = 0
    if gather:

        k = gather_with_grad(k)
        offset = rank() * n
    positive = torch.arange(n, device=q.device) + offset
    clip = torch.arange(b, device=q.device).repeat_interleave(p * h * w)
    local = _excluded(clip, clip, same_moment, other_clips_only)
    exclude = None
    if local is not None:
        exclude = torch.zeros(n, k.shape[0], dtype=torch.bool, device=q.device)
        exclude[:, offset : offset + n] = local
    return info_nce(q, k, positive, exclude, normalize, temperature)


def _excluded(q_clip: torch.Tensor, k_clip: torch.Tensor, same_moment: torch.Tensor | None,
              own_clip: bool) -> torch.Tensor | None:
    """(rows, keys) True where a key of this rank's batch is no negative of a row: other clips
    that share the row's moment, and, with `own_clip`, the row's own clip (its positive is put
    back by ``info_nce``)."""
    out = None
    if same_moment is not None:
        pair = same_moment.to(q_clip.device)[q_clip[:, None], k_clip[None, :]]
        out = pair & (q_clip[:, None] != k_clip[None, :])
    if own_clip:
        mine = q_clip[:, None] == k_clip[None, :]
        out = mine if out is None else out | mine
    return out


def step_info_nce(
    pred: torch.Tensor,
    target: torch.Tensor,
    steps: tuple[int, ...],
    same_moment: torch.Tensor | None = None,
    normalize: bool = False,
    temperature: float = 1.0,
    gather: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """InfoNCE as Eq. 1 states it: a prediction of step t picks out the target at t among the
    targets of the other time steps j != t, of its own clip and of every other clip; clips that
    share a moment with it are masked. One instance per (clip, step): both are pooled over space.

    Args:
        pred: (B, P, D, h, w) predictions.
        target: (B, N, D, h, w) every step of the target sequence.
        steps: (P,) the step of `target` that prediction p must pick out.
        same_moment: (B, B) clips sharing a moment; their cross pairs are not negatives.
        gather: Under DDP, contrast against the targets of every rank.

    Returns:
        (mean loss, top-1 accuracy).
    """
    if pred.ndim != 5 or target.ndim != 5 or pred.shape[0] != target.shape[0] or pred.shape[2] != target.shape[2]:
        raise ValueError(f"pred (B, P, D, h, w) and target (B, N, D, h, w) must agree, got {tuple(pred.shape)}, "
                         f"{tuple(target.shape)}")
    b, p, d = pred.shape[:3]
    n = target.shape[1]
    if len(steps) != p or not all(0 <= t < n for t in steps):
        raise ValueError(f"steps {steps} must give one of the {n} target steps for each of the {p} predictions")
    q = pred.mean(dim=(-2, -1)).reshape(b * p, d)
    k = target.mean(dim=(-2, -1)).reshape(b * n, d)
    offset = 0
    if gather:

        k = gather_with_grad(k)
        offset = rank() * b * n
    clip_q = torch.arange(b, device=q.device).repeat_interleave(p)
    step_q = torch.tensor(steps, device=q.device).repeat(b)
    positive = clip_q * n + step_q + offset
    local = _excluded(clip_q, torch.arange(b, device=q.device).repeat_interleave(n), same_moment, False)
    exclude = None
    if local is not None:
        exclude = torch.zeros(b * p, k.shape[0], dtype=torch.bool, device=q.device)
        exclude[:, offset : offset + b * n] = local
    return info_nce(q, k, positive, exclude, normalize, temperature)
