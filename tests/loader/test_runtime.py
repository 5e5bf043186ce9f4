"""Zero copy, the GIL, fork, pickling, stubs and the torch wrapper."""

from __future__ import annotations

import gc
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


def test_a_held_batch_is_never_written_again(tartanair: Path) -> None:
    # Stream buffers go back to the loader only when numpy and torch let go of them: a batch
    # (or a tensor over it) kept while the loader runs on, closes and is gone keeps its values.
    ds = _loader.Dataset(tartanair)
    loader = _loader.ClipLoader(ds, modalities=["rgb", "depth"], batch_size=2, size=(8, 8), num_threads=2, prefetch=1)
    it = iter(loader)
    held = next(it)
    tensor = torch.from_numpy(held["depth"])
    snapshot = {k: v.copy() for k, v in held.items() if isinstance(v, np.ndarray)}
    for _ in range(2):
        for _ in loader:
            pass
    loader.close()
    del loader, it
    gc.collect()
    for k, v in snapshot.items():
        np.testing.assert_array_equal(held[k], v, err_msg=k)
    np.testing.assert_array_equal(tensor.numpy(), snapshot["depth"])


def test_batch_arrays_own_rusts_buffer(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    batch = next(iter(_loader.ClipLoader(ds, modalities=["rgb", "depth"], batch_size=2, size=(8, 8))))
    # numpy did not allocate: the base is Rust's buffer, no ndarray in between (which would mean
    # a second buffer). A stream array's base hands its buffer back to the loader when freed;
    # the metadata's is the Vec wrapped by rust-numpy.
    for name, base in (("rgb", "ArrayOwner"), ("depth", "ArrayOwner"), ("same_moment", "PySliceContainer"),
                       ("poses", "PySliceContainer")):
        arr = batch[name]
        assert not arr.flags["OWNDATA"]
        assert type(arr.base).__name__ == base
        assert arr.flags["C_CONTIGUOUS"] and arr.flags["WRITEABLE"]
    t = torch.from_numpy(batch["rgb"])
    assert t.data_ptr() == batch["rgb"].ctypes.data


def test_the_gil_is_released_while_a_batch_decodes(tmp_path: Path) -> None:
    from tests.conftest import write_tartanair_trajectory

    write_tartanair_trajectory(tmp_path / "e/Easy/P000", 40, 240, 320)
    ds = _loader.Dataset(tmp_path)
    loader = _loader.ClipLoader(ds, modalities=["rgb", "depth", "flow"], batch_size=8, num_blocks=4, num_threads=1, size=(64, 64))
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
    loader = _loader.ClipLoader(ds, modalities=["rgb"], batch_size=2, size=(8, 8))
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
    batch = next(iter(_loader.ClipLoader(ds, modalities=["rgb"], batch_size=2, size=(8, 8))))
    queue.put(batch["rgb"].shape)


@pytest.mark.skipif(sys.platform != "linux", reason="fork start method")
def test_a_loader_built_in_a_forked_child_works(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    list(_loader.ClipLoader(ds, modalities=["rgb"], batch_size=2, size=(8, 8)))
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


def _loader_threads() -> int:
    """Threads of this process named by the loader (compass-loader-*)."""
    count = 0
    for comm in Path("/proc/self/task").glob("*/comm"):
        try:
            count += comm.read_text().startswith("compass-loader")
        except OSError:
            pass
    return count


@pytest.fixture(scope="module")
def large_rgb(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """40 full-size 640x480 frames: a batch of 16 clips x 8 steps takes a while to decode."""
    import cv2

    root = tmp_path_factory.mktemp("large")
    folder = root / "e/Easy/P000/image_left"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(40):
        cv2.imwrite(str(folder / f"{i:06d}_left.png"), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
    return root


def slow_loader(root: Path) -> _loader.ClipLoader:
    ds = _loader.Dataset(root)
    return _loader.ClipLoader(
        ds, modalities=["rgb"], batch_size=16, num_blocks=8, start_step=1, allow_overlap=True, num_threads=1, size=(64, 64)
    )


@pytest.mark.skipif(sys.platform != "linux", reason="/proc")
def test_ctrl_c_interrupts_a_waiting_next(large_rgb: Path) -> None:
    import _thread
    import signal

    # A process started in the background inherits SIGINT as ignored, and then Python (and
    # interrupt_main) leave it alone: handle it for this test, as an interactive run does.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _check_ctrl_c(large_rgb, _thread.interrupt_main)
    finally:
        signal.signal(signal.SIGINT, previous)


def _check_ctrl_c(large_rgb: Path, interrupt: Any) -> None:
    loader = slow_loader(large_rgb)
    start = time.perf_counter()
    timer = threading.Timer(0.05, interrupt)
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        next(iter(loader))
    elapsed = time.perf_counter() - start
    # The wait is interrupted within one 100 ms poll, long before 128 full frames decode.
    assert elapsed < 0.5, elapsed
    # The loader still works afterwards.
    assert next(iter(loader))["rgb"].shape[0] == 16


@pytest.mark.skipif(sys.platform != "linux", reason="/proc")
def test_dropping_or_breaking_out_stops_the_threads(large_rgb: Path) -> None:
    import gc

    gc.collect()  # loaders of earlier tests
    before = _loader_threads()
    loader = slow_loader(large_rgb)
    for _ in loader:
        break  # leave the epoch running with batches in flight
    assert _loader_threads() > before
    start = time.perf_counter()
    del loader
    assert _loader_threads() <= before
    # At most the frames already being decoded are finished first.
    assert time.perf_counter() - start < 1.0


def test_close_releases_every_thread_and_iterating_again_starts_them(tartanair: Path) -> None:
    import gc

    gc.collect()
    before = _loader_threads()
    loader = _loader.ClipLoader(_loader.Dataset(tartanair), modalities=["rgb"], batch_size=2, size=(8, 8), num_threads=16, shuffle=False)
    first = next(iter(loader))
    # A new thread names itself once it runs: on a loaded machine, give the last ones a moment.
    deadline = time.perf_counter() + 10
    while _loader_threads() < before + 16 and time.perf_counter() < deadline:
        time.sleep(0.01)
    assert _loader_threads() >= before + 16
    loader.close()
    assert _loader_threads() == before
    again = next(iter(loader))  # the cursor stayed after the first batch
    assert again["index"] == first["index"] + 1
    loader.close()
    assert _loader_threads() == before


def test_file_backed_cache(tartanair: Path, tmp_path: Path) -> None:
    ds = _loader.Dataset(tartanair)
    kw: dict[str, Any] = dict(batch_size=2, size=(8, 8), hflip=0.5, crop_scale=(0.5, 1.0), seed=2)
    plain = _loader.ClipLoader(ds, modalities=["rgb", "flow"], **kw)
    cached = _loader.ClipLoader(ds, modalities=["rgb", "flow"], cache_bytes=64 << 20, cache_dir=str(tmp_path), **kw)
    for _ in range(2):  # the second epoch is served from the cache, augmented afresh
        for a, b in zip(list(plain), list(cached), strict=True):
            np.testing.assert_array_equal(a["rgb"], b["rgb"])
            np.testing.assert_array_equal(a["flow"], b["flow"])
    stats = cached.stats()
    assert stats["cache_hits"] > 0 and stats["cache_bytes"] > 0
    assert not list(tmp_path.iterdir())  # the cache file was unlinked at once
