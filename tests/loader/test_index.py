"""Indexing of each layout and of the manifest."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from compass import _loader
from compass.errors import LayoutError
from tests.conftest import write_manifest


class TestTartanAir:
    def test_discovers_envs_difficulties_and_streams(self, tartanair: Path) -> None:
        ds = _loader.Dataset(tartanair)
        assert ds.layout == "tartanair"
        ids = [t["id"] for t in ds.trajectories()]
        assert ids == ["ocean/Easy/P000", "ocean/Hard/P001", "office/Easy/P000", "office/Hard/P001"]
        t = ds.trajectories()[0]
        assert t["streams"]["rgb"] == {"kind": "image", "count": 13}
        assert t["streams"]["flow"]["count"] == 12
        assert t["streams"]["flow_mask"]["kind"] == "mask"
        assert t["num_poses"] == 13 and t["pose_frame"] == "ned"
        # TartanAir's fx = fy = W/2, cx = W/2, cy = H/2 at the stored 32x24.
        assert t["intrinsics"] == (16.0, 16.0, 16.0, 12.0)
        files = ds.stream_files(0, "flow")
        assert Path(files[3]).name == "000003_000004_flow.npy"
        assert ds.stream_times(0, "rgb")[:3] == [0.0, 0.1, 0.2]

    def test_filters(self, tartanair: Path) -> None:
        ds = _loader.Dataset(tartanair, envs=["office"], difficulties=["hard"], modalities=["rgb", "flow"])
        assert [t["id"] for t in ds.trajectories()] == ["office/Hard/P001"]
        assert set(ds.trajectories()[0]["streams"]) == {"rgb", "flow"}
        assert len(_loader.Dataset(tartanair, trajectories=["P001"])) == 2

    def test_an_environment_or_a_trajectory_as_root(self, tartanair: Path) -> None:
        assert len(_loader.Dataset(tartanair / "office")) == 2
        assert _loader.Dataset(tartanair / "office/Easy/P000").trajectories()[0]["id"] == "office/Easy/P000"

    def test_reports_index_time(self, tartanair: Path) -> None:
        ds = _loader.Dataset(tartanair)
        assert 0 < ds.index_seconds < 5
        assert ds.num_frames == 4 * 13


class TestKitti:
    def test_sequences_times_calib_and_poses(self, tmp_path: Path) -> None:
        seq = tmp_path / "sequences" / "04"
        (seq / "image_2").mkdir(parents=True)
        (seq / "image_0").mkdir()
        for i in range(3):
            cv2.imwrite(str(seq / f"image_2/{i:06d}.png"), np.full((10, 20, 3), i, np.uint8))
            cv2.imwrite(str(seq / f"image_0/{i:06d}.png"), np.full((10, 20), i, np.uint8))
        (seq / "times.txt").write_text("0.000000e+00\n1.036330e-01\n2.072660e-01\n")
        (seq / "calib.txt").write_text(
            "P0: 7.07e2 0 6.01e2 0 0 7.07e2 1.83e2 0 0 0 1 0\nP2: 707.0912 0 601.8873 46.88 0 707.0912 183.1104 0.1 0 0 1 0.003\n"
        )
        (tmp_path / "poses").mkdir()
        (tmp_path / "poses/04.txt").write_text(
            "".join(f"1 0 0 0 0 1 0 0 0 0 1 {0.8 * i}\n" for i in range(3))
        )
        ds = _loader.Dataset(tmp_path)
        assert ds.layout == "kitti"
        t = ds.trajectories()[0]
        assert t["id"] == "04" and t["pose_frame"] == "camera"
        assert set(t["streams"]) == {"rgb", "gray"}
        assert t["intrinsics"] == (707.0912, 707.0912, 601.8873, 183.1104)
        assert ds.stream_times(0, "rgb")[1] == pytest.approx(0.103633)
        assert ds.poses(0)[2][:3] == pytest.approx([0.0, 0.0, 1.6])


class TestManifest:
    def test_streams_with_their_own_clocks(self, tmp_path: Path) -> None:
        for i in range(3):
            cv2.imwrite(str(tmp_path / f"c{i}.png"), np.zeros((8, 8, 3), np.uint8))
        np.save(tmp_path / "d0.npy", np.ones((8, 8), np.float32))
        path = write_manifest(
            tmp_path,
            [
                {
                    "id": "drive",
                    "env": "street",
                    "streams": {
                        "rgb": {"kind": "image", "files": [f"c{i}.png" for i in range(3)], "timestamps": [0.0, 0.05, 0.1]},
                        "depth": {"kind": "depth", "files": ["d0.npy"], "timestamps": [0.01]},
                    },
                }
            ],
        )
        ds = _loader.Dataset(path)
        assert ds.layout == "manifest"
        t = ds.trajectories()[0]
        assert t["streams"]["depth"] == {"kind": "depth", "count": 1}
        assert _loader.Dataset(tmp_path).layout == "manifest"  # a folder holding manifest.json

    def test_unknown_kind_is_a_layout_error(self, tmp_path: Path) -> None:
        path = write_manifest(
            tmp_path, [{"id": "x", "streams": {"lidar": {"kind": "points", "files": [], "timestamps": []}}}]
        )
        with pytest.raises(LayoutError, match="points"):
            _loader.Dataset(path)
