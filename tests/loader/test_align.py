"""Time alignment through a manifest: jittered clocks, a half-rate stream, skipped clips."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from compass import _loader
from compass.errors import AlignmentError
from tests.conftest import write_manifest


def make_streams(tmp_path: Path, frames: int = 12) -> dict[str, dict[str, object]]:
    rng = np.random.default_rng(1)
    rgb, depth, flow = [], [], []
    for i in range(frames):
        cv2.imwrite(str(tmp_path / f"c{i}.png"), np.full((8, 8, 3), i * 10, np.uint8))
        rgb.append(f"c{i}.png")
        np.save(tmp_path / f"f{i}.npy", np.full((8, 8, 2), float(i), np.float32))
        flow.append(f"f{i}.npy")
    for j in range(frames // 2):
        np.save(tmp_path / f"d{j}.npy", np.full((8, 8), float(j), np.float32))
        depth.append(f"d{j}.npy")
    rgb_t = [0.1 * i for i in range(frames)]
    return {
        "rgb": {"kind": "image", "files": rgb, "timestamps": rgb_t},
        # Depth at half the rate, on its own jittered clock.
        "depth": {
            "kind": "depth",
            "files": depth,
            "timestamps": [0.2 * j + float(rng.uniform(-0.01, 0.01)) for j in range(frames // 2)],
        },
        "flow": {
            "kind": "flow",
            "files": flow[:-1],
            "timestamps": [t + 0.002 for t in rgb_t[:-1]],
            "end_timestamps": [t + 0.002 for t in rgb_t[1:]],
        },
    }


def loader(path: Path, **kw: object) -> _loader.ClipLoader:
    args: dict[str, object] = dict(batch_size=1, num_blocks=2, size=(8, 8), shuffle=False, num_threads=1, start_step=1)
    args.update(kw)
    return _loader.ClipLoader(_loader.Dataset(path), modalities=["rgb", "depth", "flow"], **args)  # type: ignore[arg-type]


def test_previous_policy_takes_the_last_half_rate_sample(tmp_path: Path) -> None:
    streams = make_streams(tmp_path)
    path = write_manifest(tmp_path, [{"id": "t", "streams": streams}])
    tol = 0.21
    depth_t = np.array(streams["depth"]["timestamps"])  # type: ignore[index]

    def expected_depth(frame: int) -> float | None:
        t = 0.1 * frame
        ok = np.nonzero((depth_t <= t + 1e-6) & (t - depth_t <= tol + 1e-6))[0]
        return float(ok.max()) if len(ok) else None

    ld = loader(path, align="previous", tolerance=tol)
    batches = list(ld)
    for b in batches:
        for n, f in enumerate(b["frames"][0, :, 0]):
            assert b["depth"][0, n, 0, 0, 0, 0] == expected_depth(int(f))
        np.testing.assert_array_equal(b["flow"][0, :, 0, 0, 0, 0], b["frames"][0, :, 0].astype(np.float32))
    # 11 candidate starts (2-frame clips, step 1): a clip is delivered exactly when every
    # frame has depth and flow (frame 11 has no flow); the others are counted, never mismatched.
    valid = [s for s in range(11) if all(expected_depth(f) is not None and f < 11 for f in (s, s + 1))]
    assert [int(b["frames"][0, 0, 0]) for b in batches] == valid
    assert ld.stats()["skipped_unaligned"] == 11 - len(valid) > 0


def test_nearest_policy_skips_frames_without_depth(tmp_path: Path) -> None:
    streams = make_streams(tmp_path)
    streams["depth"]["timestamps"] = [0.2 * j + 0.003 for j in range(6)]  # type: ignore[index]
    path = write_manifest(tmp_path, [{"id": "t", "streams": streams}])
    ld = loader(path, align="nearest", num_blocks=1)
    batches = list(ld)
    # Only even frames have a depth sample within half an rgb period.
    assert [int(b["frames"][0, 0, 0]) for b in batches] == [0, 2, 4, 6, 8, 10]
    for b in batches:
        assert b["depth"][0, 0, 0, 0, 0, 0] == pytest.approx(b["frames"][0, 0, 0] / 2)
    assert ld.stats()["skipped_unaligned"] == 12 - 6


def test_exact_policy_and_a_missing_stream(tmp_path: Path) -> None:
    streams = make_streams(tmp_path)
    path = write_manifest(tmp_path, [{"id": "t", "streams": streams}])
    with pytest.raises(Exception, match="no batch"):
        loader(path, align="exact")  # jittered depth never matches exactly
    del streams["depth"]
    path = write_manifest(tmp_path, [{"id": "t", "streams": streams}])
    with pytest.raises(AlignmentError, match="depth"):
        loader(path)


def test_poses_are_interpolated_at_frame_times(tmp_path: Path) -> None:
    streams = make_streams(tmp_path)
    del streams["depth"]
    h = float(np.sqrt(0.5))
    poses = {"timestamps": [0.0, 2.0], "values": [[0, 0, 0, 0, 0, 0, 1], [2, 0, 0, 0, 0, h, h]]}
    path = write_manifest(tmp_path, [{"id": "t", "streams": streams, "poses": poses}])
    ds = _loader.Dataset(path)
    b = next(iter(_loader.ClipLoader(ds, modalities=["rgb", "flow"], batch_size=1, num_blocks=1, size=(8, 8), shuffle=False, start_step=5)))
    t = b["timestamps"][0, 0, 0]
    p = b["poses"][0, 0, 0]
    assert p[0] == pytest.approx(t)  # linear translation
    assert 2 * np.arccos(p[6]) == pytest.approx(np.pi / 2 * t / 2.0)  # slerp angle
