"""Determinism across thread counts, sharding, the same-moment mask, negatives and resume."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from compass import _loader

AUG = dict(crop_scale=(0.5, 1.0), hflip=0.5, color_jitter=(0.3, 0.3, 0.3), size=(12, 16))


def epoch(loader: _loader.ClipLoader) -> list[dict[str, Any]]:
    return list(loader)


def assert_same(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> None:
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], np.ndarray):
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)
            else:
                assert x[k] == y[k], k


def test_same_seed_same_batches_with_1_and_2_threads(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    mods = ["rgb", "depth", "flow", "seg"]
    one = _loader.ClipLoader(ds, modalities=mods, batch_size=3, seed=3, num_threads=1, **AUG)  # type: ignore[arg-type]
    two = _loader.ClipLoader(ds, modalities=mods, batch_size=3, seed=3, num_threads=2, **AUG)  # type: ignore[arg-type]
    assert one.num_threads == 1 and two.num_threads == 2
    assert_same(epoch(one), epoch(two))
    # The next epoch is shuffled and augmented differently.
    e1 = epoch(one)
    assert e1[0]["epoch"] == 1
    other = _loader.ClipLoader(ds, modalities=mods, batch_size=3, seed=3, num_threads=2, **AUG)  # type: ignore[arg-type]
    e0 = epoch(other)
    assert any(not np.array_equal(x["rgb"], y["rgb"]) for x, y in zip(e0, e1))


def test_shards_are_disjoint_cover_and_have_equal_lengths(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    seen: set[tuple[int, int]] = set()
    lengths = []
    total = None
    for rank in range(3):
        ld = _loader.ClipLoader(ds, modalities=["rgb"], batch_size=2, start_step=1, rank=rank, world_size=3, size=(8, 8), seed=9)
        total = ld.num_clips
        batches = epoch(ld)
        lengths.append(len(batches))
        for b in batches:
            for t, f in zip(b["traj_index"], b["frames"][:, 0, 0]):
                key = (int(t), int(f))
                assert key not in seen, "a clip on two ranks"
                seen.add(key)
    assert len(set(lengths)) == 1 and lengths[0] > 0
    assert total is not None and total - len(seen) < 3 * 2  # all but the undividable tail


def test_same_moment_mask_marks_overlapping_clips(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair, trajectories=["office/Easy/P000"])
    # One trajectory, overlapping starts, overlap allowed: the mask must mark the pairs.
    ld = _loader.ClipLoader(ds, modalities=["rgb"], batch_size=4, num_blocks=4, start_step=1, allow_overlap=True, size=(8, 8))
    for b in ld:
        starts = b["frames"][:, 0, 0]
        expected = np.abs(starts[:, None] - starts[None, :]) < 4
        np.testing.assert_array_equal(b["same_moment"], expected)
        assert b["same_moment"].diagonal().all()
    # Without allow_overlap, no two clips of a batch share a moment.
    ds4 = _loader.Dataset(tartanair)
    ld = _loader.ClipLoader(ds4, modalities=["rgb"], batch_size=4, num_blocks=4, start_step=2, size=(8, 8))
    for b in epoch(ld)[:-1]:
        m = b["same_moment"].copy()
        np.fill_diagonal(m, False)
        assert not m.any()


def test_hard_negatives_come_from_the_same_trajectory_far_away(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    ld = _loader.ClipLoader(ds, modalities=["rgb", "flow"], batch_size=2, num_blocks=2, hard_negatives=2, min_gap=3, size=(8, 8))
    b = next(iter(ld))
    assert b["neg_rgb"].shape == (2, 2, 2, 3, 1, 8, 8)
    assert b["neg_flow"].shape == (2, 2, 2, 2, 1, 8, 8)
    starts = b["frames"][:, 0, 0]
    neg_starts = b["neg_frames"][:, :, 0, 0]
    assert (np.abs(neg_starts - starts[:, None]) >= 2 + 3).all()
    # Negatives are decoded like positives: flow u of frame f is 2 + f in the fixture, times 8/32.
    np.testing.assert_allclose(b["neg_flow"][:, :, 0, 0, 0, 0, 0], (2.0 + neg_starts) * 8 / 32)


def test_resume_continues_the_exact_sequence(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    kw: dict[str, Any] = dict(batch_size=2, seed=4, start_step=1, **AUG)
    full = epoch(_loader.ClipLoader(ds, modalities=["rgb", "depth"], **kw))
    first = _loader.ClipLoader(ds, modalities=["rgb", "depth"], **kw)
    it = iter(first)
    next(it)
    next(it)
    state = first.state_dict()
    assert state == {"epoch": 0, "batch": 2}
    del first, it
    resumed = _loader.ClipLoader(ds, modalities=["rgb", "depth"], **kw)
    resumed.load_state_dict(state)
    assert_same(full[2:], epoch(resumed))
    assert resumed.state_dict() == {"epoch": 1, "batch": 0}


def test_breaking_out_and_iterating_again_continues(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    kw: dict[str, Any] = dict(batch_size=2, seed=1, size=(8, 8), start_step=1)
    full = epoch(_loader.ClipLoader(ds, modalities=["rgb"], **kw))
    ld = _loader.ClipLoader(ds, modalities=["rgb"], **kw)
    got = []
    for b in ld:
        got.append(b)
        if len(got) == 3:
            break
    got.extend(ld)
    assert_same(full, got)
    ld.close()


def test_bad_arguments_are_value_errors(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    with pytest.raises(ValueError, match="rank"):
        _loader.ClipLoader(ds, modalities=["rgb"], rank=2, world_size=2)
    with pytest.raises(ValueError, match="make no batch"):
        _loader.ClipLoader(ds, modalities=["rgb"], batch_size=1000)
    with pytest.raises(ValueError, match="depth_mode"):
        _loader.ClipLoader(ds, modalities=["rgb"], depth_mode="bilinear")
