"""The built-in world: exact flow, photometric consistency, masks, conventions, determinism."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from compass import _loader
from compass.synth import TartanAirSpec, scenes, write_tartanair
from compass.utils.cli import image_size

SIZE = (48, 64)  # (H, W)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("world")
    spec = TartanAirSpec(envs=("city", "rooms", "forest"), frames=6, size=SIZE, seed=3)
    return write_tartanair(out, spec, progress=False)


def trajectories(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.glob("*/*/P*/pose_left.txt"))


def test_layout_and_loader(world: Path) -> None:
    ds = _loader.Dataset(world)
    assert [t["id"] for t in ds.trajectories()] == [
        "city/Easy/P000", "city/Hard/P000", "forest/Easy/P000", "forest/Hard/P000", "rooms/Easy/P000", "rooms/Hard/P000",
    ]
    t = ds.trajectories()[0]
    assert t["streams"]["rgb"]["count"] == 6 and t["streams"]["flow"]["count"] == 5
    assert t["intrinsics"] == (32.0, 32.0, 32.0, 24.0)  # W/2, W/2, W/2, H/2
    loader = _loader.ClipLoader(ds, modalities=["rgb", "depth", "flow", "flow_mask", "seg"], batch_size=2, num_blocks=2, size=(24, 32))
    batch = next(iter(loader))
    assert batch["rgb"].shape == (2, 2, 3, 1, 24, 32)
    assert json.loads((world / "synth-complete.json").read_text())["frames"] == 6


def test_flow_agrees_with_depth_and_pose(world: Path) -> None:
    h, w = SIZE
    fx = fy = w / 2
    cx, cy = w / 2, h / 2
    checked = 0
    for traj in trajectories(world):
        poses = np.loadtxt(traj / "pose_left.txt")
        for t in range(len(poses) - 1):
            depth = np.load(traj / f"depth_left/{t:06d}_left_depth.npy")
            flow = np.load(traj / f"flow/{t:06d}_{t + 1:06d}_flow.npy")
            mask = np.load(traj / f"flow/{t:06d}_{t + 1:06d}_mask.npy")
            ra, rb = quat_to_matrix(poses[t, 3:]), quat_to_matrix(poses[t + 1, 3:])
            vv, uu = np.mgrid[0:h:3, 0:w:3]
            z = depth[vv, uu]
            body = np.stack([z, z * (uu - cx) / fx, z * (vv - cy) / fy], axis=-1)
            world_pts = body @ ra.T + poses[t, :3]
            pb = (world_pts - poses[t + 1, :3]) @ rb
            u2 = cx + fx * pb[..., 1] / pb[..., 0]
            v2 = cy + fy * pb[..., 2] / pb[..., 0]
            valid = mask[vv, uu] == 0
            err = np.hypot(u2 - uu - flow[vv, uu, 0], v2 - vv - flow[vv, uu, 1])[valid]
            assert err.max() < 0.01, (traj, t, err.max())
            checked += valid.sum()
    assert checked > 1000


def test_photometric_consistency(world: Path) -> None:
    h, w = SIZE
    diffs = []
    for traj in trajectories(world):
        for t in range(5):
            a = cv2.imread(str(traj / f"image_left/{t:06d}_left.png")).astype(np.float32)
            b = cv2.imread(str(traj / f"image_left/{t + 1:06d}_left.png")).astype(np.float32)
            flow = np.load(traj / f"flow/{t:06d}_{t + 1:06d}_flow.npy")
            mask = np.load(traj / f"flow/{t:06d}_{t + 1:06d}_mask.npy")
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            warped = cv2.remap(b, xx + flow[..., 0], yy + flow[..., 1], cv2.INTER_LINEAR)
            inner = np.zeros_like(mask, bool)
            inner[1:-1, 1:-1] = True
            valid = (mask == 0) & inner
            diffs.append(np.abs(warped - a).max(axis=-1)[valid])
    d = np.concatenate(diffs)
    # Solid textures move with the geometry: most pixels match closely; what remains is fog
    # changing with distance and texture detail finer than a pixel.
    assert np.median(d) < 4, np.median(d)
    assert np.percentile(d, 90) < 25, np.percentile(d, 90)


def two_frame_scene(tmp_path: Path, move: list[float]) -> tuple[dict[str, np.ndarray], Path]:
    scene = {
        "objects": [
            {"shape": {"type": "plane", "normal": [0, 0, -1], "offset": 0}, "id": 1,
             "material": {"texture": "checker", "color": [0.8, 0.8, 0.8], "color2": [0.3, 0.3, 0.3], "scale": 1.0}},
            {"shape": {"type": "box", "center": [20, 0, -5], "half": [0.5, 30, 5]}, "id": 2,
             "material": {"texture": "noise", "color": [0.2, 0.4, 0.8], "color2": [0.8, 0.8, 0.2], "scale": 0.7}},
            {"shape": {"type": "box", "center": [5, 0, -1.5], "half": [0.5, 0.6, 1.5]}, "id": 3,
             "material": {"texture": "bricks", "color": [0.7, 0.3, 0.2], "color2": [0.9, 0.9, 0.9], "scale": 0.5}},
        ],
        "lighting": {"sun_dir": [0.3, 0.2, -1], "sun_color": [0.9, 0.85, 0.8], "ambient": [0.3, 0.3, 0.3],
                     "sky_top": [0.3, 0.5, 0.9], "sky_horizon": [0.8, 0.85, 0.9], "fog_color": [0.7, 0.7, 0.75],
                     "fog_density": 0.0},
    }
    p0 = [0.0, 0.0, -1.5, 0, 0, 0, 1]
    p1 = [move[0], move[1], -1.5 + move[2], 0, 0, 0, 1]
    out = tmp_path / "t"
    _loader.synth_write_frames(json.dumps(scene), [p0, p1], SIZE, out)
    return {
        "flow": np.load(out / "flow/000000_000001_flow.npy"),
        "mask": np.load(out / "flow/000000_000001_mask.npy"),
        "seg": np.load(out / "seg_left/000000_left_seg.npy"),
    }, out


def test_mask_flags_an_occluder_and_pixels_leaving_the_view(tmp_path: Path) -> None:
    f, _ = two_frame_scene(tmp_path, [0.0, 0.6, 0.0])  # 0.6 m to the right
    mask, seg = f["mask"], f["seg"]
    # Moving right, the near box (id 3) sweeps left over what is behind it: wall (2) and ground
    # (1) pixels just left of the box are occluded in the next frame, never the box itself.
    occluded = mask == 10
    assert occluded.any()
    assert set(np.unique(seg[occluded])) <= {1, 2} and 2 in seg[occluded]
    rows, cols = np.nonzero(occluded)
    box_cols = np.nonzero((seg == 3).any(axis=0))[0]
    assert cols.max() < box_cols.min() + 1
    # Near points move left: the leftmost column leaves the view (the sky, 10 km away, barely
    # moves); nothing leaves on the right.
    near = seg[:, 0] != 0
    assert near.sum() > 10 and (mask[near, 0] == 100).all()
    assert (mask[:, -1] != 100).all()


def test_ned_conventions(tmp_path: Path, world: Path) -> None:
    # A camera moving image-right (+y body) sees static points move left (u decreases).
    f, _ = two_frame_scene(tmp_path, [0.0, 0.3, 0.0])
    valid = f["mask"] == 0
    assert (f["flow"][..., 0][valid] < 0).all()
    # Moving forward (+x): points below the centre move down.
    f, _ = two_frame_scene(tmp_path / "fwd", [0.5, 0.0, 0.0])
    lower = f["mask"][-10:] == 0
    assert (f["flow"][-10:, :, 1][lower] > 0).all()
    # Trajectories move forward in their own body frame and quaternions are unit.
    for traj in trajectories(world):
        poses = np.loadtxt(traj / "pose_left.txt")
        assert np.allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0, atol=1e-6)
        for i in range(len(poses) - 1):
            rel = quat_to_matrix(poses[i, 3:]).T @ (poses[i + 1, :3] - poses[i, :3])
            assert rel[0] > 0.8 * np.linalg.norm(rel), (traj, i, rel)


def digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes_other_seed_other_data(tmp_path: Path) -> None:
    spec = TartanAirSpec(envs=("garden",), difficulties=("Hard",), frames=3, size=(24, 32), seed=5)
    a = digest(write_tartanair(tmp_path / "a", spec, progress=False, num_threads=1))
    b = digest(write_tartanair(tmp_path / "b", spec, progress=False, num_threads=2))
    assert a == b and len(a) > 10
    other = TartanAirSpec(envs=("garden",), difficulties=("Hard",), frames=3, size=(24, 32), seed=6)
    c = digest(write_tartanair(tmp_path / "c", other, progress=False))
    assert c.keys() == a.keys() and c != a


def test_every_environment_renders_distinctly() -> None:
    means = []
    for name in scenes.ENVIRONMENTS:
        env = scenes.build(name, 0)
        route_point = [float(env.route[0, 0]), float(env.route[0, 1]), -env.height, 0, 0, 0, 1]
        frame = _loader.synth_render(env.scene_json(), route_point, (24, 32))
        assert frame["rgb"].shape == (24, 32, 3) and frame["depth"].min() > 0
        means.append(frame["rgb"].reshape(-1, 3).mean(axis=0))
    assert len(scenes.ENVIRONMENTS) >= 8
    m = np.array(means)
    assert min(np.abs(m[i] - m[j]).max() for i in range(len(m)) for j in range(i + 1, len(m))) > 1.0


def test_cli(tmp_path: Path) -> None:
    run = lambda *a: subprocess.run([sys.executable, "-m", "compass.synth", *a], capture_output=True, text=True)  # noqa: E731
    assert "TartanAir" in run("tartanair", "--help").stdout
    bad = run("tartanair", "--out", str(tmp_path), "--size", "big")
    assert bad.returncode == 2 and "320x240" in bad.stderr
    ok = run("tartanair", "--out", str(tmp_path / "o"), "--envs", "rooms", "--difficulties", "Easy",
             "--frames", "2", "--size", "32x24", "--quiet")
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "o/rooms/Easy/P000/flow/000000_000001_flow.npy").is_file()
    assert image_size("640x480") == (480, 640)


def test_default_dataset_is_generated_once_and_reused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from compass.synth import tartanair as synth_tartanair

    monkeypatch.setenv("COMPASS_DATA_DIR", str(tmp_path))
    tiny = TartanAirSpec(envs=("rooms",), difficulties=("Easy",), frames=2, size=(16, 24))
    root = synth_tartanair.default_dataset(progress=False, spec=tiny)
    assert root == tmp_path / "builtin-tartanair-v1" == synth_tartanair.default_root()
    stamp = (root / "rooms/Easy/P000/pose_left.txt").stat().st_mtime_ns
    assert synth_tartanair.default_dataset(progress=False, spec=tiny) == root
    assert (root / "rooms/Easy/P000/pose_left.txt").stat().st_mtime_ns == stamp  # reused
    # A different spec regenerates the set.
    other = TartanAirSpec(envs=("garden",), difficulties=("Easy",), frames=2, size=(16, 24))
    synth_tartanair.default_dataset(progress=False, spec=other)
    assert (root / "garden").is_dir() and not (root / "rooms").exists()
    # The default spec stays under 1 GB even uncompressed: RGB 3 + depth 4 + flow 8 + mask 1 +
    # seg 1 bytes per pixel, 8 x 2 x 150 frames of 160x120.
    d = synth_tartanair.DEFAULT_SPEC
    assert len(d.envs) * len(d.difficulties) * d.frames * d.size[0] * d.size[1] * 17 < 1e9


def test_interrupted_run_resumes(tmp_path: Path) -> None:
    spec = TartanAirSpec(envs=("rooms",), difficulties=("Easy", "Hard"), frames=3, size=(16, 24))
    out = write_tartanair(tmp_path, spec, progress=False)
    # Lose one trajectory's completion (as an interrupted run would): only it is rewritten.
    (out / "rooms/Hard/P000/pose_left.txt").unlink()
    easy = (out / "rooms/Easy/P000/image_left/000000_left.png").stat().st_mtime_ns
    write_tartanair(tmp_path, spec, progress=False)
    assert (out / "rooms/Hard/P000/pose_left.txt").is_file()
    assert (out / "rooms/Easy/P000/image_left/000000_left.png").stat().st_mtime_ns == easy


def clearance(objects: list[dict], p: np.ndarray) -> float:
    """Distance from point `p` to the nearest solid (bounded) object, negative inside one."""
    best = np.inf
    for o in objects:
        s = o["shape"]
        if s["type"] == "sphere":
            d = np.linalg.norm(p - np.array(s["center"])) - s["radius"]
        elif s["type"] == "cylinder":
            radial = np.hypot(p[0] - s["x"], p[1] - s["y"]) - s["radius"]
            vertical = max(s["z0"] - p[2], p[2] - s["z1"])
            d = max(radial, vertical) if radial < 0 or vertical < 0 else np.hypot(radial, vertical)
        elif s["type"] == "box":
            c, half, yaw = np.array(s["center"]), np.array(s["half"]), s.get("yaw", 0.0)
            q = p - c
            local = np.array([np.cos(yaw) * q[0] + np.sin(yaw) * q[1], -np.sin(yaw) * q[0] + np.cos(yaw) * q[1], q[2]])
            e = np.abs(local) - half
            d = np.linalg.norm(np.maximum(e, 0)) + min(e.max(), 0)
        else:
            continue
        best = min(best, d)
    return float(best)


@pytest.mark.parametrize("name", list(scenes.ENVIRONMENTS))
def test_camera_paths_never_pass_through_geometry(name: str) -> None:
    from compass.synth import paths

    env = scenes.build(name, 11)
    for difficulty, style in paths.STYLES.items():
        poses = paths.camera_path(env.route, env.height, 400, style, np.random.default_rng(1), env.jitter, env.closed)
        gaps = [clearance(env.objects, p[:3]) for p in poses[::4]]
        assert min(gaps) > 0.25, (name, difficulty, min(gaps))
        # Above the ground (z < 0 in NED) and below any ceiling.
        assert (poses[:, 2] < -0.3).all()


def test_other_sets_are_deterministic(tmp_path: Path) -> None:
    from compass.synth.drone import DroneSpec, write_drone
    from compass.synth.kitti import KittiSpec, write_kitti
    from compass.synth.racing import RacingSpec, write_racing

    for name, write, spec in (
        ("racing", write_racing, RacingSpec(tracks=3, runs=1, frames=3, size=(16, 24))),
        ("drone", write_drone, DroneSpec(runs=3, frames=3, size=(16, 24))),
        ("kitti", write_kitti, KittiSpec(sequences=2, frames=3, long_m=5, size=(16, 24))),
    ):
        a = digest(write(tmp_path / f"{name}-a", spec, progress=False, num_threads=1))
        b = digest(write(tmp_path / f"{name}-b", spec, progress=False, num_threads=2))
        assert a == b, name
