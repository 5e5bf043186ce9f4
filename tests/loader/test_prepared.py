"""The prepared cache (``prepared_dir``) and ``python -m compass.data.prepare``: frames served
from disk equal decoded ones; a changed source and a damaged entry are decoded again; two
loaders can fill one folder at once; the folder's size is bounded."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from compass import _loader
from compass.data.prepare import main as prepare_main

SETTINGS = dict(modalities=["rgb", "depth", "flow"], batch_size=2, num_blocks=3, size=(12, 16), shuffle=False,
                num_threads=1, crop_scale=(0.7, 1.0), hflip=0.5, seed=3)


def batches(root: Path, **extra: object) -> tuple[list[dict[str, np.ndarray]], dict[str, int]]:
    loader = _loader.ClipLoader(_loader.Dataset(root), **{**SETTINGS, **extra})
    out = [{k: v.copy() for k, v in b.items() if isinstance(v, np.ndarray)} for b in loader]
    stats = loader.stats()
    loader.close()
    return out, stats


def entries(folder: Path) -> list[Path]:
    return sorted(folder.glob("*/*.prep"))


def assert_same(a: list[dict[str, np.ndarray]], b: list[dict[str, np.ndarray]]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_a_second_run_reads_the_prepared_frames_and_they_equal_decoded_ones(tartanair_copy: Path, tmp_path: Path) -> None:
    prep = tmp_path / "prep"
    plain, _ = batches(tartanair_copy)
    first, s1 = batches(tartanair_copy, prepared_dir=str(prep))
    assert s1["prepared_written"] > 0 and s1["prepared_hits"] == 0
    second, s2 = batches(tartanair_copy, prepared_dir=str(prep))
    assert s2["prepared_hits"] == s1["prepared_written"] and s2["prepared_written"] == 0
    assert_same(plain, first)
    assert_same(plain, second)  # crops and flips drawn after the cache, as without it
    # Other settings are other entries, never the wrong frames.
    other, s3 = batches(tartanair_copy, prepared_dir=str(prep), size=(8, 8))
    assert s3["prepared_hits"] == 0 and s3["prepared_written"] > 0


def test_a_changed_source_and_a_damaged_entry_are_decoded_again(tartanair_copy: Path, tmp_path: Path) -> None:
    prep = tmp_path / "prep"
    batches(tartanair_copy, prepared_dir=str(prep))
    # A frame rewritten (another image, another size on disk and mtime).
    png = tartanair_copy / "office/Easy/P000/image_left/000001_left.png"
    cv2.imwrite(str(png), np.full((24, 32, 3), 200, np.uint8))
    os.utime(png, ns=(time.time_ns(), time.time_ns() + 10**9))
    fresh, s = batches(tartanair_copy, prepared_dir=str(prep))
    assert s["prepared_misses"] >= 1
    assert_same(batches(tartanair_copy)[0], fresh)
    # Entries cut short or with flipped bits: decoded again, counted, rewritten.
    damaged = entries(prep)[:3]
    damaged[0].write_bytes(damaged[0].read_bytes()[:40])
    data = bytearray(damaged[1].read_bytes())
    data[-1] ^= 0xFF
    damaged[1].write_bytes(bytes(data))
    damaged[2].write_bytes(b"not an entry at all")
    again, s = batches(tartanair_copy, prepared_dir=str(prep))
    assert s["prepared_damaged"] == 3
    assert_same(batches(tartanair_copy)[0], again)
    _, s = batches(tartanair_copy, prepared_dir=str(prep))
    assert s["prepared_damaged"] == 0 and s["prepared_misses"] == 0


def test_two_loaders_fill_one_folder_at_once(tartanair_copy: Path, tmp_path: Path) -> None:
    prep = tmp_path / "prep"
    results: list[list[dict[str, np.ndarray]]] = []

    def run() -> None:
        results.append(batches(tartanair_copy, prepared_dir=str(prep))[0])

    threads = [threading.Thread(target=run) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    plain = batches(tartanair_copy)[0]
    for r in results:
        assert_same(plain, r)
    assert not list(prep.glob("*/.tmp-*"))
    after, s = batches(tartanair_copy, prepared_dir=str(prep))
    assert s["prepared_damaged"] == 0 and s["prepared_misses"] == 0
    assert_same(plain, after)


def test_the_folder_holds_no_more_than_its_bound(tartanair_copy: Path, tmp_path: Path) -> None:
    prep = tmp_path / "prep"
    _, s = batches(tartanair_copy, prepared_dir=str(prep), prepared_bytes=20_000)
    assert 0 < s["prepared_written"] and sum(p.stat().st_size for p in entries(prep)) <= 20_000
    _, unbounded = batches(tartanair_copy, prepared_dir=str(tmp_path / "all"))
    assert unbounded["prepared_written"] > s["prepared_written"]


def test_the_prepare_command_fills_the_folder_ahead_of_a_run(tartanair_copy: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    prep = tmp_path / "prep"
    args = [str(tartanair_copy), "--out", str(prep), "--size", "16x12", "--crop-scale", "0.7", "--quiet"]
    assert prepare_main(args) == 0
    out = capsys.readouterr().out
    # 4 trajectories x (9 RGB + 9 depth + 8 flow) frames.
    assert "104 frames of" in out and "104 missed, 104 written" in out
    assert prepare_main(args) == 0 and "104 frames found, 0 missed, 0 written" in capsys.readouterr().out
    # A run with the pretraining loader's depth and flow scaling (prepare's default) reads it all.
    _, s = batches(tartanair_copy, prepared_dir=str(prep), depth_scale=0.1, flow_scale=0.1, depth_max=100.0)
    assert s["prepared_misses"] == 0 and s["prepared_hits"] > 0
    # Without --size: a default run's (the cpu scale's 64x64).
    assert prepare_main([str(tartanair_copy), "--out", str(tmp_path / "default"), "--quiet"]) == 0
    assert "104 written" in capsys.readouterr().out
