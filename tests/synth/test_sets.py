"""The racing, drone and KITTI-layout sets: formats, labels, splits and geometry."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from compass import _loader
from compass.data.annotations import clips, read_drone_txt, read_video_annotations
from compass.errors import MissingFileError, ParseError
from compass.synth.drone import DT, DroneSpec, write_drone
from compass.synth.kitti import KittiSpec, ned_to_kitti, write_kitti
from compass.synth.racing import RacingSpec, write_racing


@pytest.fixture(scope="module")
def racing(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_racing(tmp_path_factory.mktemp("racing"), RacingSpec(tracks=4, runs=1, frames=30, size=(24, 32)), progress=False)


@pytest.fixture(scope="module")
def drone(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_drone(tmp_path_factory.mktemp("drone"), DroneSpec(runs=3, frames=20, size=(24, 32)), progress=False)


@pytest.fixture(scope="module")
def kitti(tmp_path_factory: pytest.TempPathFactory) -> Path:
    spec = KittiSpec(sequences=11, frames=4, long_m=25.0, size=(16, 48))
    return write_kitti(tmp_path_factory.mktemp("kitti"), spec, progress=False)


class TestRacing:
    def test_annotations_parse_and_point_at_images(self, racing: Path) -> None:
        videos = read_video_annotations(racing / "racing_seen_train_ann.json", "steering")
        assert set(videos) == {f"track{k}_run0" for k in range(4)}
        frames = [f for v in videos.values() for f in v if f is not None]
        assert len(frames) == 4 * 21  # the first 70 % of each run's 30 frames
        for f in frames[:5]:
            assert (racing / f.image).is_file()
        steering = np.array([f.target[0] for f in frames])
        assert ((steering >= 0) & (steering <= 1)).all()
        assert steering.std() > 0.01  # turns and recoveries, not a constant
        assert len(clips(videos, 2)) == 4 * 20

    def test_seen_and_unseen_splits(self, racing: Path) -> None:
        ann = lambda name: json.loads((racing / f"racing_{name}_ann.json").read_text())["ann"]  # noqa: E731
        images = lambda a, v: {f["img_rel_path"] for f in a[v]}  # noqa: E731
        seen = {part: ann(f"seen_{part}") for part in ("train", "val", "test")}
        assert set(seen["train"]) == set(seen["val"]) == set(seen["test"])  # the same tracks, other frames
        for v in seen["train"]:
            parts = [images(seen[p], v) for p in ("train", "val", "test")]
            assert sum(map(len, parts)) == len(set().union(*parts)) == 30
        unseen = {part: ann(f"unseen_{part}") for part in ("train", "val", "test")}
        tracks = lambda a: {v.split("_")[0] for v in a}  # noqa: E731
        assert tracks(unseen["train"]) == {"track0", "track1"}
        assert tracks(unseen["val"]) == {"track2"} and tracks(unseen["test"]) == {"track3"}

    def test_perturbed_car_recovers_and_labels_lead_the_turns(self) -> None:
        from compass.synth.common import tangents
        from compass.synth.racing import HALF_WIDTH, drive, track

        _, centre = track(0, 0)
        poses, steering = drive(centre, 400, np.random.default_rng(0))
        tang = tangents(centre)
        normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
        near = [int(np.argmin(((centre - p[:2]) ** 2).sum(1))) for p in poses]
        lateral = np.array([np.dot(p[:2] - centre[i], normal[i]) for p, i in zip(poses, near)])
        lane = np.sign(lateral.mean()) * HALF_WIDTH / 2
        # Pushed off its line by the perturbation, the car comes back: it never gets near the
        # cones (1.6 m from the lane's centre) and its deviation changes sign.
        deviation = lateral - lane
        assert np.abs(deviation).max() < 1.0 and deviation.min() < 0 < deviation.max()
        assert steering.std() > 0.02
        # The label is the controller's command; the car adds the perturbation, so the labels
        # lead the turns it makes.
        yaw = np.unwrap([2 * math.atan2(q[2], q[3]) for q in poses[:, 3:]])
        assert np.corrcoef(steering[:-1] - 0.5, np.diff(yaw))[0, 1] > 0.3


@pytest.mark.parametrize("which", ["racing", "drone"])
def test_the_loader_indexes_the_set(which: str, request: pytest.FixtureRequest) -> None:
    root = request.getfixturevalue(which)
    ds = _loader.Dataset(root)
    assert ds.layout == "manifest" and len(ds) >= 3
    batch = next(iter(_loader.ClipLoader(ds, modalities=["rgb"], batch_size=2, num_blocks=2, size=(24, 32))))
    assert batch["rgb"].shape == (2, 2, 3, 1, 24, 32) and np.isfinite(batch["poses"]).all()


class TestDrone:
    def test_annotations_parse_with_velocities_in_the_reference_ranges(self, drone: Path) -> None:
        train = read_video_annotations(drone / "drone_train_ann.json", "vel")
        val = read_video_annotations(drone / "drone_val_ann.json", "vel")
        test = read_video_annotations(drone / "drone_test_ann.json", "vel")
        assert set(train) == {"run00"} and set(val) == {"run01"} and set(test) == {"run02"}  # whole flights
        vel = np.array([f.target for v in train.values() for f in v if f is not None])
        lo, hi = np.array([-1, -3, -3, -1]), np.array([7, 3, 3, 1])
        assert ((vel >= lo) & (vel <= hi)).all()
        assert vel[:, 0].mean() > 2  # flying forward
        assert len(clips(train, 3)) == 18

    def test_velocities_integrate_to_the_ground_truth_poses(self, drone: Path) -> None:
        from tests.synth.test_world import quat_to_matrix

        poses = np.loadtxt(drone / "poses/run00.txt")
        vel = np.array([f.target for f in read_video_annotations(drone / "drone_train_ann.json", "vel")["run00"] if f])
        for t in range(len(poses) - 1):
            step = quat_to_matrix(poses[t, 3:]) @ vel[t, :3] * DT
            np.testing.assert_allclose(poses[t, :3] + step, poses[t + 1, :3], atol=1e-6)

    def test_reader_errors_name_the_file(self, tmp_path: Path) -> None:
        with pytest.raises(MissingFileError):
            read_video_annotations(tmp_path / "none.json", "vel")
        bad = tmp_path / "bad.json"
        bad.write_text('{"type": "video", "ann": {"a": [{"img_rel_path": "x.png", "vel": [1, 2]}]}}')
        with pytest.raises(ParseError, match="bad.json"):
            read_video_annotations(bad, "vel")
        txt = tmp_path / "a.txt"
        txt.write_text("img/0.png,1,0,0,0.1\nimg/1.png,2,0,0\n")
        with pytest.raises(ParseError, match="a.txt:2"):
            read_drone_txt(txt)


class TestKitti:
    def test_layout_indexes_with_flow_times_calib_and_poses(self, kitti: Path) -> None:
        ds = _loader.Dataset(kitti)
        assert ds.layout == "kitti"
        ids = [t["id"] for t in ds.trajectories()]
        assert ids == [f"{i:02d}" for i in range(11)]
        t = ds.trajectories()[9]
        # 25 m at no less than 0.85 m per frame (the car's slowest): 31 frames, 30 flows.
        assert t["streams"]["rgb"]["count"] == 31 and t["streams"]["flow"]["count"] == 30
        assert t["intrinsics"] == (24.0, 24.0, 24.0, 8.0) and t["pose_frame"] == "camera"
        loader = _loader.ClipLoader(ds, modalities=["rgb", "flow"], batch_size=2, num_blocks=2, size=(16, 48))
        assert next(iter(loader))["flow"].shape == (2, 2, 2, 1, 16, 48)

    def test_poses_chain_to_the_trajectory_length(self, kitti: Path) -> None:
        for seq, least in (("09", 25.0), ("10", 25.0), ("00", 0.0)):
            rows = np.loadtxt(kitti / f"poses/{seq}.txt")
            np.testing.assert_allclose(rows[0], [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0], atol=1e-9)
            # Chain the relative motions, as an odometry evaluation does, and compare.
            mats = [np.vstack([r.reshape(3, 4), [0, 0, 0, 1]]) for r in rows]
            chained = [np.eye(4)]
            for a, b in zip(mats, mats[1:]):
                chained.append(chained[-1] @ (np.linalg.inv(a) @ b))
            np.testing.assert_allclose(np.array(chained)[:, :3, 3], np.array(mats)[:, :3, 3], atol=1e-6)
            length = np.linalg.norm(np.diff(np.array(mats)[:, :3, 3], axis=0), axis=1).sum()
            assert length >= least
            # The car drives forward: +z in KITTI's camera frame.
            assert rows[-1, 11] > 0.5 * np.linalg.norm(rows[-1, [3, 7, 11]])
        assert KittiSpec().long_m == 1000.0  # the default: 09 and 10 reach the 800 m segments

    def test_ned_to_kitti_axes(self) -> None:
        # Moving 1 m forward (NED +x) is +z in the camera frame; 1 m right (+y) is +x.
        poses = np.array([[0, 0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 0, 0, 1], [0, 1, 0, 0, 0, 0, 1.0]])
        rows = ned_to_kitti(poses)
        np.testing.assert_allclose(rows[1, [3, 7, 11]], [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(rows[2, [3, 7, 11]], [1, 0, 0], atol=1e-12)
