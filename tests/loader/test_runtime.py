"""Zero copy, the GIL, fork, pickling, stubs and the torch wrapper."""

from __future__ import annotations

import multiprocessing as mp
import pickle
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from compass import _loader
from compass.data import LoaderConfig, TorchClipLoader, rgb_to_float
from compass.errors import ForkError


def test_batch_arrays_own_rusts_buffer(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    batch = next(iter(_loader.ClipLoader(ds, ["rgb", "depth"], batch_size=2, size=(8, 8))))
    for name in ("rgb", "depth", "same_moment", "poses"):
        arr = batch[name]
        # numpy did not allocate: the base is the Rust Vec wrapped by rust-numpy, no ndarray
        # in between (which would mean a second buffer).
        assert not arr.flags["OWNDATA"]
        assert type(arr.base).__name__ == "PySliceContainer"
        assert arr.flags["C_CONTIGUOUS"]
    t = torch.from_numpy(batch["rgb"])
    assert t.data_ptr() == batch["rgb"].ctypes.data


def test_the_gil_is_released_while_a_batch_decodes(tmp_path: Path) -> None:
    from tests.conftest import write_tartanair_trajectory

    write_tartanair_trajectory(tmp_path / "e/Easy/P000", 40, 240, 320)
    ds = _loader.Dataset(tmp_path)
    loader = _loader.ClipLoader(ds, ["rgb", "depth", "flow"], batch_size=8, num_blocks=4, num_threads=1, size=(64, 64))
    ticks: list[float] = []
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    thread = threading.Thread(target=spin)
    thread.start()
    start = time.perf_counter()
    next(iter(loader))  # decodes 32 frames x 3 modalities at 320x240
    end = time.perf_counter()
    stop.set()
    thread.join()
    inside = [t for t in ticks if start <= t <= end]
    # The Python thread kept running throughout the wait: no gap longer than 50 ms.
    assert end - start > 0.02
    gaps = np.diff([start, *inside, end])
    assert len(inside) >= 5 and gaps.max() < 0.05, (end - start, gaps.max())


def _child(loader: Any, queue: Any) -> None:
    try:
        next(iter(loader))
        queue.put("no error")
    except ForkError as e:
        queue.put(f"ForkError: {e}")
    except Exception as e:  # pragma: no cover - reported to the parent
        queue.put(f"{type(e).__name__}: {e}")


@pytest.mark.skipif(sys.platform != "linux", reason="fork start method")
def test_use_after_fork_fails_at_once(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    loader = _loader.ClipLoader(ds, ["rgb"], batch_size=2, size=(8, 8))
    next(iter(loader))  # the parent's threads are running
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(loader, queue))
    proc.start()
    proc.join(timeout=20)
    assert proc.exitcode == 0, "the child hung or crashed"
    message = queue.get(timeout=5)
    assert message.startswith("ForkError") and "num_workers=0" in message
    # A loader created in a child works there (its pool is built after the fork).


def _child_builds_its_own(root: str, queue: Any) -> None:
    ds = _loader.Dataset(root)
    batch = next(iter(_loader.ClipLoader(ds, ["rgb"], batch_size=2, size=(8, 8))))
    queue.put(batch["rgb"].shape)


@pytest.mark.skipif(sys.platform != "linux", reason="fork start method")
def test_a_loader_built_in_a_forked_child_works(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    list(_loader.ClipLoader(ds, ["rgb"], batch_size=2, size=(8, 8)))
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child_builds_its_own, args=(str(tartanair), queue))
    proc.start()
    proc.join(timeout=20)
    assert proc.exitcode == 0
    assert queue.get(timeout=5) == (2, 4, 3, 1, 8, 8)


def test_dataset_pickles(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair, envs=["ocean"])
    again = pickle.loads(pickle.dumps(ds))
    assert [t["id"] for t in again.trajectories()] == [t["id"] for t in ds.trajectories()]


def test_stubs_match_the_module() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "compass._loader"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr


class TestTorchClipLoader:
    def test_tensors_share_memory_and_state_round_trips(self, tartanair: Path) -> None:
        cfg = LoaderConfig(batch_size=2, size=(8, 8), modalities=("rgb", "flow"))
        loader = TorchClipLoader(tartanair, cfg)
        assert len(loader) == loader.num_clips // 2
        batch = next(iter(loader))
        assert batch["rgb"].dtype == torch.uint8 and batch["rgb"].shape == (2, 4, 3, 1, 8, 8)
        assert batch["flow"].dtype == torch.float32
        assert batch["same_moment"].dtype == torch.bool
        x = rgb_to_float(batch["rgb"])
        assert x.dtype == torch.float32 and x.shape == batch["rgb"].shape
        state = loader.state_dict()
        assert state == {"epoch": 0, "batch": 1}
        loader.load_state_dict(state)
        assert next(iter(loader))["index"] == 1
        loader.close()
