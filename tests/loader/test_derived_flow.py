"""Flow derived from depth and poses (``flow_source``) and ``python -m compass.data.flow``.

The built-in world's flow files are exact (reprojected with the renderer's own depth and
poses), so flow derived from the depth and pose files it wrote must equal them."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from compass import _loader
from compass.data import flow as flow_cli
from compass.errors import LoaderError
from compass.synth import TartanAirSpec, write_tartanair


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    spec = TartanAirSpec(envs=("rooms", "city"), difficulties=("Easy", "Hard"), frames=6, size=(24, 32), seed=5)
    return write_tartanair(tmp_path_factory.mktemp("world"), spec, progress=False)


def without(world: Path, tmp_path: Path, *folders: str) -> Path:
    """A copy of the world without the named folders in any trajectory."""
    root = tmp_path / "copy"
    shutil.copytree(world, root)
    for name in folders:
        for d in root.glob(f"*/*/*/{name}"):
            shutil.rmtree(d)
    return root


def test_derived_flow_equals_the_worlds_exact_flow(world: Path) -> None:
    ds = _loader.Dataset(world)
    pairs = 0
    for ti, t in enumerate(ds.trajectories()):
        assert t["derivable"] == ["flow", "flow_mask"]
        for i, (f, m) in enumerate(zip(ds.stream_files(ti, "flow"), ds.stream_files(ti, "flow_mask"), strict=True)):
            flow, mask = ds.derive_flow(ti, i)
            assert flow.dtype == np.float32 and flow.shape == (24, 32, 2) and mask.shape == (24, 32)
            # Poses are read back from 9-digit text: a millionth of a pixel apart, not bits.
            np.testing.assert_allclose(flow, np.load(f), atol=1e-3)
            assert (mask == np.load(m)).mean() >= 0.999
            pairs += 1
    assert pairs == 20
    with pytest.raises(LoaderError, match="past the last"):
        ds.derive_flow(0, 5)


def test_the_loader_derives_the_same_flow_through_resize_crop_and_flip(world: Path) -> None:
    ds = _loader.Dataset(world)
    common = dict(modalities=["rgb", "flow", "flow_mask"], batch_size=4, num_blocks=2, size=(16, 20), hflip=0.5,
                  crop_scale=(0.5, 1.0), seed=7, num_threads=1)
    batches = {src: list(_loader.ClipLoader(ds, flow_source=src, **common)) for src in ("files", "depth_pose")}
    flipped = 0
    for a, b in zip(batches["files"], batches["depth_pose"], strict=True):
        np.testing.assert_allclose(b["flow"], a["flow"], atol=1e-3)
        assert (b["flow_mask"] == a["flow_mask"]).mean() >= 0.999
        np.testing.assert_array_equal(a["flipped"], b["flipped"])
        flipped += int(a["flipped"].sum())
    assert flipped > 0  # the flip (which negates u) was exercised


def test_auto_derives_flow_where_the_files_are_missing(world: Path, tmp_path: Path) -> None:
    root = without(world, tmp_path, "flow")
    ds = _loader.Dataset(root)
    assert "flow" not in ds.trajectories()[0]["streams"]
    batch = next(iter(_loader.ClipLoader(ds, modalities=["rgb", "depth", "flow"], batch_size=2, num_blocks=2,
                                         size=(24, 32), num_threads=1)))
    assert batch["flow"].shape == (2, 2, 2, 1, 24, 32) and np.abs(batch["flow"]).max() > 0
    with pytest.raises(LoaderError, match="flow_source to 'auto'"):
        _loader.ClipLoader(ds, modalities=["rgb", "flow"], batch_size=2, num_blocks=2, flow_source="files")
    with pytest.raises(LoaderError, match="flow_source must be one of"):
        _loader.ClipLoader(ds, modalities=["rgb", "flow"], flow_source="guess")


def test_the_flow_command_writes_what_the_loader_reads_and_resumes(world: Path, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    root = without(world, tmp_path, "flow")
    assert flow_cli.main([str(root), "--quiet", "--threads", "2"]) == 0
    assert "wrote 20 flow pairs" in capsys.readouterr().out
    for written in sorted(root.glob("*/*/*/flow/*.npy")):
        exact = np.load(world / written.relative_to(root))
        if written.name.endswith("_flow.npy"):
            np.testing.assert_allclose(np.load(written), exact, atol=1e-3)
        else:
            assert (np.load(written) == exact).mean() >= 0.999
    ds = _loader.Dataset(root)
    assert next(iter(_loader.ClipLoader(ds, modalities=["rgb", "flow", "flow_mask"], batch_size=2, num_blocks=2,
                                        flow_source="files", num_threads=1)))["flow"].shape[2] == 2
    # Resumable: nothing left to do, then only the pair that was removed.
    assert flow_cli.write_flow(root, progress=False, log=lambda _: None) == 0
    next(root.glob("rooms/Easy/P000/flow/000002_000003_flow.npy")).unlink()
    assert flow_cli.write_flow(root, progress=False, log=lambda _: None) == 1
    assert not list(root.glob("*/*/*/flow/*.tmp"))


def test_image_only_trajectories_get_dis_flow_and_depth_pose_is_refused(world: Path, tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    root = without(world, tmp_path, "flow", "depth_left")
    assert flow_cli.main([str(root), "--method", "depth_pose", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--method dis" in err[0], err
    assert flow_cli.write_flow(root, trajectories=["rooms/Easy/P000"], progress=False, log=lambda _: None) == 5
    flow = np.load(root / "rooms/Easy/P000/flow/000000_000001_flow.npy")
    mask = np.load(root / "rooms/Easy/P000/flow/000000_000001_mask.npy")
    assert flow.shape == (24, 32, 2) and set(np.unique(mask)) <= {0, flow_cli.MASK_OUT_OF_VIEW}


def test_the_flow_writer_says_which_method_it_used_and_what_was_there(world: Path, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    root = without(world, tmp_path, "flow")
    assert flow_cli.main([str(root), "--quiet", "--trajectories", "rooms/Easy/P000"]) == 0
    first = capsys.readouterr().out
    assert "by depth_pose" in first and "0 already present" in first, first
    assert flow_cli.main([str(root), "--quiet", "--trajectories", "rooms/Easy/P000"]) == 0
    again = capsys.readouterr().out
    written = int(first.split("wrote ")[1].split()[0])
    assert f"wrote 0 flow pairs; {written} already present" in again, again


def test_flow_from_nan_depth_is_refused_not_written(world: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    root = without(world, tmp_path, "flow")
    bad = sorted(root.glob("rooms/Easy/P000/depth_left/*.npy"))[2]
    depth = np.load(bad)
    depth[:4, :4] = np.nan  # a sensor's hole
    np.save(bad, depth)
    assert flow_cli.main([str(root), "--quiet", "--trajectories", "rooms/Easy/P000", "--threads", "1"]) == 2
    err = capsys.readouterr().err
    assert bad.name in err and ("not finite" in err or "NaN" in err) and len(err.strip().splitlines()) == 1, err
    assert not list(root.glob("rooms/Easy/P000/flow/000002_000003_*.npy"))
    for name in ("000001_000002_flow.npy", "000002_000003_flow.npy"):  # neither pair that reads it
        flow = root / "rooms/Easy/P000/flow" / name
        assert not flow.exists() or np.isfinite(np.load(flow)).all()


def test_a_stop_ends_the_flow_writer_within_a_pair_and_it_resumes(world: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    import signal
    import threading
    import time

    root = without(world, tmp_path, "flow")
    slow = flow_cli._compute

    def compute(*args: object) -> None:
        time.sleep(0.2)
        slow(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(flow_cli, "_compute", compute)
    threading.Timer(0.5, signal.raise_signal, (signal.SIGINT,)).start()
    started = time.monotonic()
    assert flow_cli.main([str(root), "--quiet", "--threads", "1"]) == 130
    assert time.monotonic() - started < 1.5
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "SIGINT: stopped" in err[0] and "again" in err[0], err
    written = len(list(root.glob("*/*/*/flow/*_flow.npy")))
    assert 0 < written < 20  # 4 trajectories x 5 pairs: the rest was not started
    monkeypatch.setattr(flow_cli, "_compute", slow)
    assert flow_cli.main([str(root), "--quiet"]) == 0
    assert f"{written} already present" in capsys.readouterr().out
