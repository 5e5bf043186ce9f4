"""Every error kind: its class, its built-in base class and the file named in the message."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import compass
from compass import _loader
from compass.errors import (
    DecodeError,
    InvalidDataError,
    LayoutError,
    LoaderError,
    LoaderIOError,
    MissingFileError,
    ParseError,
)

P0 = "office/Easy/P000"


def first_error(root: Path, modalities: list[str], **kw: object) -> BaseException:
    ds = _loader.Dataset(root, trajectories=[P0])
    loader = _loader.ClipLoader(ds, modalities=modalities, batch_size=1, num_blocks=2, shuffle=False, size=(8, 8), **kw)  # type: ignore[arg-type]
    with pytest.raises(LoaderError) as info:
        for _ in loader:
            pass
    return info.value


def check(err: BaseException, cls: type, builtin: type, name: str) -> None:
    assert isinstance(err, cls) and isinstance(err, builtin) and isinstance(err, LoaderError)
    assert name in str(err), str(err)


def test_missing_root(tmp_path: Path) -> None:
    with pytest.raises(MissingFileError) as info:
        _loader.Dataset(tmp_path / "nowhere")
    check(info.value, MissingFileError, FileNotFoundError, "nowhere")


def test_missing_frame(tartanair_copy: Path) -> None:
    traj = tartanair_copy / P0
    (traj / "depth_left/000002_left_depth.npy").unlink()
    (traj / "depth_left/000008_left_depth.npy").unlink()
    with pytest.raises(MissingFileError) as info:
        _loader.Dataset(tartanair_copy)
    check(info.value, MissingFileError, FileNotFoundError, "000002_left_depth.npy")


def test_file_removed_after_indexing(tartanair_copy: Path) -> None:
    ds = _loader.Dataset(tartanair_copy, trajectories=[P0])
    (tartanair_copy / P0 / "image_left/000000_left.png").unlink()
    loader = _loader.ClipLoader(ds, modalities=["rgb"], batch_size=1, num_blocks=2, shuffle=False, size=(8, 8))
    with pytest.raises(MissingFileError) as info:
        list(loader)
    check(info.value, MissingFileError, FileNotFoundError, "000000_left.png")


def test_truncated_png(tartanair_copy: Path) -> None:
    path = tartanair_copy / P0 / "image_left/000001_left.png"
    path.write_bytes(path.read_bytes()[:60])
    check(first_error(tartanair_copy, ["rgb"]), DecodeError, ValueError, "000001_left.png")


def test_corrupt_npy(tartanair_copy: Path) -> None:
    (tartanair_copy / P0 / "flow/000000_000001_flow.npy").write_bytes(b"garbage")
    check(first_error(tartanair_copy, ["rgb", "flow"]), DecodeError, ValueError, "000000_000001_flow.npy")


def test_wrong_dtype(tartanair_copy: Path) -> None:
    np.save(tartanair_copy / P0 / "depth_left/000000_left_depth.npy", np.ones((24, 32), np.float64))
    err = first_error(tartanair_copy, ["depth"])
    check(err, InvalidDataError, ValueError, "000000_left_depth.npy")
    assert "<f8" in str(err)


def test_wrong_shape(tartanair_copy: Path) -> None:
    np.save(tartanair_copy / P0 / "flow/000001_000002_flow.npy", np.ones((24, 32, 1), np.float32))
    err = first_error(tartanair_copy, ["rgb", "flow"])
    check(err, InvalidDataError, ValueError, "000001_000002_flow.npy")
    assert "2 channels" in str(err)


def test_nan_depth(tartanair_copy: Path) -> None:
    depth = np.ones((24, 32), np.float32)
    depth[3, 4] = np.nan
    np.save(tartanair_copy / P0 / "depth_left/000001_left_depth.npy", depth)
    err = first_error(tartanair_copy, ["depth"])
    check(err, InvalidDataError, ValueError, "000001_left_depth.npy")
    assert "NaN" in str(err)
    # With the check off, NaN passes through.
    ds = _loader.Dataset(tartanair_copy, trajectories=[P0])
    batches = list(_loader.ClipLoader(ds, modalities=["depth"], batch_size=1, num_blocks=2, shuffle=False, size=(24, 32),
                                      check_finite=False))
    assert np.isnan(batches[0]["depth"]).any()


def test_unreadable_pose_file(tartanair_copy: Path) -> None:
    (tartanair_copy / P0 / "pose_left.txt").write_text("0 0 0 0 0 0 1\n1 2 three 0 0 0 1\n")
    with pytest.raises(ParseError) as info:
        _loader.Dataset(tartanair_copy)
    check(info.value, ParseError, ValueError, "pose_left.txt:2")


def test_unreadable_calibration(tmp_path: Path) -> None:
    seq = tmp_path / "sequences/00"
    (seq / "image_2").mkdir(parents=True)
    (seq / "calib.txt").write_text("P2: 1 2 3\n")
    with pytest.raises(ParseError) as info:
        _loader.Dataset(tmp_path)
    check(info.value, ParseError, ValueError, "calib.txt:1")


def test_frame_counts_disagree(tartanair_copy: Path) -> None:
    (tartanair_copy / P0 / "seg_left/000008_left_seg.npy").unlink()
    with pytest.raises(LayoutError) as info:
        _loader.Dataset(tartanair_copy)
    check(info.value, LayoutError, ValueError, "seg_left")


def test_unknown_layout(tmp_path: Path) -> None:
    (tmp_path / "stuff").mkdir()
    with pytest.raises(LayoutError) as info:
        _loader.Dataset(tmp_path)
    check(info.value, LayoutError, ValueError, str(tmp_path))


def test_unreadable_file(tartanair_copy: Path) -> None:
    # A folder where a frame should be: reading fails with an OS error (not "missing"), which
    # works the same for root, whom permissions would not stop.
    path = tartanair_copy / P0 / "image_left/000001_left.png"
    path.unlink()
    path.mkdir()
    check(first_error(tartanair_copy, ["rgb"]), LoaderIOError, OSError, "000001_left.png")


def test_skip_mode_counts_and_reports(tartanair_copy: Path) -> None:
    (tartanair_copy / P0 / "image_left/000003_left.png").write_bytes(b"broken")
    ds = _loader.Dataset(tartanair_copy, trajectories=[P0])
    loader = _loader.ClipLoader(ds, modalities=["rgb"], batch_size=2, num_blocks=2, shuffle=False, size=(8, 8), on_error="skip")
    batches = list(loader)
    stats = loader.stats()
    assert stats["skipped_errors"] == sum(b["skipped"] for b in batches) == 1
    assert "000003_left.png" in stats["errors"][0]
    assert sum(b["rgb"].shape[0] for b in batches) == stats["clips"]


def test_skipped_clips_leave_the_others_and_their_negatives_intact(tmp_path: Path, tartanair_copy: Path) -> None:
    # Each frame task writes into its batch's arrays; a clip that fails is left out and the clips
    # after it close up. Their arrays, negatives too, must be those of a loader over intact data.
    from tests.conftest import write_tartanair

    intact = write_tartanair(tmp_path / "intact", frames=9)
    (tartanair_copy / P0 / "depth_left/000000_left_depth.npy").write_bytes(b"broken")
    kw: dict[str, Any] = dict(batch_size=3, num_blocks=2, shuffle=False, size=(8, 8), hard_negatives=1, min_gap=1,
                              start_step=1, allow_overlap=True, on_error="skip", num_threads=2)

    def batches(root: Path) -> list[dict[str, Any]]:
        return list(_loader.ClipLoader(_loader.Dataset(root, trajectories=[P0]), modalities=["depth", "flow"], **kw))

    moved = 0
    for broken, whole in zip(batches(tartanair_copy), batches(intact), strict=True):
        assert broken["skipped"] == whole["depth"].shape[0] - broken["depth"].shape[0]
        slots = {tuple(whole["frames"][i].ravel()): i for i in range(whole["depth"].shape[0])}
        for i in range(broken["depth"].shape[0]):
            j = slots[tuple(broken["frames"][i].ravel())]
            moved += j != i
            for key in ("depth", "flow", "neg_depth", "neg_flow", "neg_frames", "poses"):
                np.testing.assert_array_equal(broken[key][i], whole[key][j], err_msg=f"{key} of clip {i}")
    assert moved > 0  # a clip did close up over a skipped one


def test_exceptions_are_exported() -> None:
    assert compass.DecodeError is DecodeError
    assert issubclass(compass.MissingFileError, FileNotFoundError)
