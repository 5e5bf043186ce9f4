"""Contrastive objectives: InfoNCE with dense per-cell positives, as DPC scores them
(docs/reference.md, section 3) and COMPASS's three losses use them.

A query row is one (clip, step, cell); its positive is the key of the same clip, step and cell;
every other key in the batch is a negative, except pairs of different clips that share a
moment (the loader's ``same_moment`` mask), which would be false negatives. Scores are raw dot
products by default (DPC: no normalisation, temperature 1); L2 normalisation and a temperature
are options (CMC-style baselines).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["dense_info_nce", "info_nce", "same_moment_mask"]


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
        from compass.utils.dist import gather_with_grad, rank

        k = gather_with_grad(k)
        offset = rank() * n
    positive = torch.arange(n, device=q.device) + offset
    exclude = None
    if same_moment is not None:
        clip = torch.arange(b, device=q.device).repeat_interleave(p * h * w)
        pair = same_moment.to(q.device)[clip[:, None], clip[None, :]]
        local = pair & (clip[:, None] != clip[None, :])
        exclude = torch.zeros(n, k.shape[0], dtype=torch.bool, device=q.device)
        exclude[:, offset : offset + n] = local
    return info_nce(q, k, positive, exclude, normalize, temperature)
