"""The contrastive objectives against a slow reference written plainly with loops."""

from __future__ import annotations

import math

import pytest
import torch

from compass.losses import dense_info_nce, info_nce, same_moment_mask


def slow_dense(pred: torch.Tensor, target: torch.Tensor, same: torch.Tensor | None) -> float:
    """Loops over clips, steps and cells: -log softmax of the positive among allowed keys."""
    b, p, d, h, w = pred.shape
    rows = [(i, s, y, x) for i in range(b) for s in range(p) for y in range(h) for x in range(w)]
    total = 0.0
    for (i, s, y, x) in rows:
        q = pred[i, s, :, y, x]
        logits = []
        pos = None
        for (j, t, v, u) in rows:
            if (j, t, v, u) == (i, s, y, x):
                pos = len(logits)
            elif same is not None and j != i and bool(same[i, j]):
                continue
            logits.append(float(q @ target[j, t, :, v, u]))
        assert pos is not None
        m = max(logits)
        lse = m + math.log(sum(math.exp(z - m) for z in logits))
        total += lse - logits[pos]
    return total / len(rows)


def test_dense_loss_matches_the_slow_reference() -> None:
    torch.manual_seed(0)
    pred, target = torch.randn(3, 2, 4, 2, 2), torch.randn(3, 2, 4, 2, 2)
    loss, _ = dense_info_nce(pred, target)
    assert float(loss) == pytest.approx(slow_dense(pred, target, None), rel=1e-5)
    same = torch.tensor([[True, True, False], [True, True, False], [False, False, True]])
    loss, _ = dense_info_nce(pred, target, same)
    assert float(loss) == pytest.approx(slow_dense(pred, target, same), rel=1e-5)


def test_separable_positives_give_a_loss_near_zero() -> None:
    torch.manual_seed(1)
    codes = torch.nn.functional.normalize(torch.randn(2 * 3 * 4, 64), dim=1) * 30
    x = codes.reshape(2, 3, 2, 2, 64).permute(0, 1, 4, 2, 3)  # (B, P, D, h, w)
    loss, acc = dense_info_nce(x, x)
    assert float(loss) < 1e-3 and float(acc) == 1.0


def test_a_known_positive_margin_gives_the_closed_form_loss() -> None:
    """Rows whose positive scores c and every negative 0 have loss log(e^c + N - 1) - c: log N at
    c = 0, falling with c. Keys are a shuffled basis, so a wrong positive index (or a wrong row
    order in the flattening) scores 0 instead of c and gives another loss."""
    b, p, h, w = 3, 2, 2, 2
    n = b * p * h * w
    order = torch.randperm(n, generator=torch.Generator().manual_seed(2))
    basis = torch.eye(n)[order]  # row r of the flattened keys is e_order[r]
    keys = basis.reshape(b, p, h, w, n).permute(0, 1, 4, 2, 3)  # (B, P, D, h, w)
    for c in (0.0, 1.0, 3.0):
        loss, acc = dense_info_nce(keys * c, keys)
        assert float(loss) == pytest.approx(math.log(math.exp(c) + n - 1) - c, rel=1e-5)
        if c > 0:
            assert float(acc) == 1.0
    # The same features with the keys shifted by one clip: the positive is no longer the match.
    shifted, _ = dense_info_nce(keys * 3.0, torch.roll(keys, 1, dims=0))
    assert float(shifted) == pytest.approx(math.log(math.exp(3.0) + n - 1), rel=1e-5)


def test_masked_false_negatives_are_excluded() -> None:
    torch.manual_seed(3)
    q, k = torch.randn(4, 8), torch.randn(4, 8)
    exclude = torch.zeros(4, 4, dtype=torch.bool)
    exclude[0, 1] = True
    full, _ = info_nce(q[:1], k, torch.tensor([0]))
    masked, _ = info_nce(q[:1], k, torch.tensor([0]), exclude[:1])
    reduced, _ = info_nce(q[:1], k[[0, 2, 3]], torch.tensor([0]))
    assert float(masked) == pytest.approx(float(reduced)) and float(masked) < float(full)
    # The positive itself is never excluded.
    exclude[0, 0] = True
    again, _ = info_nce(q[:1], k, torch.tensor([0]), exclude[:1])
    assert float(again) == pytest.approx(float(masked))


def test_normalisation_temperature_and_errors() -> None:
    torch.manual_seed(4)
    q = torch.randn(5, 256)  # nearly orthogonal: cosine ~ 0 off the diagonal
    loss, _ = info_nce(q, q, torch.arange(5), normalize=True, temperature=0.07)
    assert float(loss) < 0.1
    with pytest.raises(ValueError, match="temperature"):
        info_nce(q, q, torch.arange(5), temperature=0)
    with pytest.raises(ValueError):
        dense_info_nce(torch.randn(2, 1, 3, 1, 1), torch.randn(2, 1, 4, 1, 1))


def test_same_moment_mask_from_metadata() -> None:
    traj = torch.tensor([0, 0, 1, 0])
    start = torch.tensor([0, 3, 0, 10])
    m = same_moment_mask(traj, start, span=4)
    assert m.tolist() == [[True, True, False, False], [True, True, False, False], [False, False, True, False], [False, False, False, True]]
