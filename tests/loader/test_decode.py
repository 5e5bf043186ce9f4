"""Decoding against OpenCV and numpy, resizing against cv2.resize, flow scaling and flipping."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from compass import _loader


def smooth_image(h: int, w: int, channels: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    planes = [((xx * (3 + c) + yy * (5 - c)) % 256) for c in range(channels)]
    img = np.stack(planes, axis=-1) + rng.integers(-30, 30, (h, w, channels))
    return np.clip(img, 0, 255).astype(np.uint8)


# Twelve real TartanAir RGB frames (camera-like PNGs, rows mostly Paeth- and Up-filtered).
REAL_FRAMES = Path(os.environ.get("COMPASS_TARTANAIR_REAL", "/nonexistent")) / "image_left"


class TestPng:
    @pytest.mark.skipif(not REAL_FRAMES.is_dir(), reason="COMPASS_TARTANAIR_REAL names no folder of real TartanAir frames")
    def test_real_tartanair_frames_are_bit_identical_to_opencv(self) -> None:
        frames = sorted(REAL_FRAMES.glob("*.png"))
        assert frames
        for path in frames:
            ours = _loader.decode_file(path)
            theirs = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB)
            assert ours.shape == (480, 640, 3)
            np.testing.assert_array_equal(ours, theirs, err_msg=str(path))

    @pytest.mark.parametrize("channels", [1, 3, 4])
    def test_8bit_is_bit_identical_to_opencv(self, tmp_path: Path, channels: int) -> None:
        img = smooth_image(37, 53, channels)
        path = tmp_path / "x.png"
        bgr = img if channels == 1 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR if channels == 3 else cv2.COLOR_RGBA2BGRA)
        cv2.imwrite(str(path), bgr)
        ours = _loader.decode_file(path)
        theirs = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        theirs = theirs[..., None] if theirs.ndim == 2 else theirs
        if channels == 3:
            theirs = cv2.cvtColor(theirs, cv2.COLOR_BGR2RGB)
        elif channels == 4:
            theirs = cv2.cvtColor(theirs, cv2.COLOR_BGRA2RGBA)
        assert ours.dtype == np.uint8 and ours.shape == (37, 53, channels)
        np.testing.assert_array_equal(ours, theirs)

    def test_16bit(self, tmp_path: Path) -> None:
        img = (np.arange(20 * 30 * 3).reshape(20, 30, 3) * 97 % 65536).astype(np.uint16)
        path = tmp_path / "x16.png"
        cv2.imwrite(str(path), img)
        ours = _loader.decode_file(path)
        assert ours.dtype == np.uint16
        np.testing.assert_array_equal(ours, cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB))


class TestJpeg:
    def test_close_to_opencv(self, tmp_path: Path) -> None:
        img = smooth_image(48, 64, 3)
        path = tmp_path / "x.jpg"
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        ours = _loader.decode_file(path).astype(int)
        theirs = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(int)
        # Decoders differ in IDCT rounding and chroma upsampling (visible only at the sharp
        # wrap-around edges of this image); both decode the same stream.
        diff = np.abs(ours - theirs)
        assert diff.mean() < 1.0
        assert np.percentile(diff, 99) <= 8

    @pytest.mark.parametrize("progressive", [False, True])
    def test_a_truncated_file_is_a_decode_error_in_the_loader_and_in_verify(self, tmp_path: Path, progressive: bool) -> None:
        """Cut short, a JPEG would decode with its lost part grey; it is refused, naming the file."""
        import json

        from compass.data.verify import verify
        from compass.errors import DecodeError

        data = tmp_path / "data"
        data.mkdir()
        for i in range(3):
            cv2.imwrite(str(data / f"{i}.jpg"), cv2.cvtColor(smooth_image(48, 64, 3, seed=i), cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])
        whole = (data / "1.jpg").read_bytes()
        (data / "1.jpg").write_bytes(whole[: len(whole) * 2 // 3])
        assert _loader.decode_file(data / "0.jpg").shape == (48, 64, 3)
        for read in (_loader.decode_file, _loader.probe_file):
            with pytest.raises(DecodeError, match=r"1\.jpg.*truncated"):
                read(data / "1.jpg")
        manifest = {"version": 1, "trajectories": [{"id": "t", "streams": {
            "rgb": {"kind": "image", "files": ["0.jpg", "1.jpg", "2.jpg"], "timestamps": [0.0, 0.1, 0.2]}}}]}
        (data / "manifest.json").write_text(json.dumps(manifest))
        report = verify(data, values=False)
        assert report["damaged"] == ["t"]
        assert "1.jpg" in " ".join(report["trajectories"][0]["problems"])


class TestNpy:
    @pytest.mark.parametrize("dtype", [np.float32, np.float16, np.uint8, np.uint16])
    def test_dtypes(self, tmp_path: Path, dtype: type) -> None:
        arr = (np.arange(6 * 4 * 2).reshape(6, 4, 2) % 200).astype(dtype)
        np.save(tmp_path / "a.npy", arr)
        ours = _loader.decode_file(tmp_path / "a.npy")
        expected = arr.astype(np.float32) if dtype == np.float16 else arr
        assert ours.dtype == expected.dtype
        np.testing.assert_array_equal(ours, expected)

    def test_2d_gets_a_channel_axis(self, tmp_path: Path) -> None:
        np.save(tmp_path / "d.npy", np.ones((5, 7), np.float32))
        assert _loader.decode_file(tmp_path / "d.npy").shape == (5, 7, 1)


class TestResize:
    @pytest.mark.parametrize("size", [(128, 128), (120, 160), (37, 61)])
    def test_area_downscale_within_one_level_of_opencv(self, tmp_path: Path, size: tuple[int, int]) -> None:
        img = smooth_image(480, 640, 3, seed=3)
        path = tmp_path / "big.png"
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        ours = _loader.load_frame(path, "image", size)  # (3, H, W)
        theirs = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
        assert ours.shape == theirs.shape
        assert np.abs(ours.astype(int) - theirs.astype(int)).max() <= 1

    def test_flow_vectors_scale_with_the_size_ratio(self, tmp_path: Path) -> None:
        flow = np.stack([np.full((48, 64), 8.0), np.full((48, 64), -4.0)], axis=-1).astype(np.float32)
        np.save(tmp_path / "f.npy", flow)
        out = _loader.load_frame(tmp_path / "f.npy", "flow", (12, 32))
        np.testing.assert_allclose(out[0], 4.0)  # u * 32/64
        np.testing.assert_allclose(out[1], -1.0)  # v * 12/48
        out = _loader.load_frame(tmp_path / "f.npy", "flow", (12, 32), flow_scale=0.05)
        np.testing.assert_allclose(out[0], 0.2, rtol=1e-6)

    def test_depth_and_seg_are_never_blended(self, tmp_path: Path) -> None:
        depth = np.where(np.arange(64)[None, :] < 31, 10000.0, 3.0).repeat(48, 0).astype(np.float32)
        np.save(tmp_path / "d.npy", depth)
        for mode in ("nearest", "min"):
            out = _loader.load_frame(tmp_path / "d.npy", "depth", (12, 10), depth_mode=mode)
            assert set(np.unique(out)) <= {3.0, 10000.0}
        seg = (np.arange(64)[None, :] // 9).repeat(48, 0).astype(np.uint8)
        np.save(tmp_path / "s.npy", seg)
        out = _loader.load_frame(tmp_path / "s.npy", "seg", (12, 10))
        assert set(np.unique(out)) <= set(np.unique(seg))


class TestClipTransform:
    def test_flip_negates_u_and_mirrors_every_modality(self, tartanair: Path) -> None:
        ds = _loader.Dataset(tartanair, trajectories=["office/Easy/P000"])
        kw = dict(batch_size=1, num_blocks=2, size=(24, 32), shuffle=False, num_threads=1)
        plain = next(iter(_loader.ClipLoader(ds, modalities=["rgb", "depth", "flow"], **kw)))
        flipped = next(iter(_loader.ClipLoader(ds, modalities=["rgb", "depth", "flow"], hflip=1.0, **kw)))
        assert flipped["flipped"].all() and not plain["flipped"].any()
        np.testing.assert_array_equal(flipped["rgb"], plain["rgb"][..., ::-1])
        np.testing.assert_array_equal(flipped["depth"], plain["depth"][..., ::-1])
        np.testing.assert_array_equal(flipped["flow"][:, :, 0], -plain["flow"][:, :, 0, ..., ::-1])
        np.testing.assert_array_equal(flipped["flow"][:, :, 1], plain["flow"][:, :, 1, ..., ::-1])
        # The principal point mirrors too.
        assert flipped["intrinsics"][0, 2] == pytest.approx(32 - plain["intrinsics"][0, 2])

    def test_crop_is_shared_by_all_modalities_of_a_clip(self, tartanair: Path) -> None:
        ds = _loader.Dataset(tartanair, trajectories=["office/Easy/P000"])
        loader = _loader.ClipLoader(
            ds, modalities=["rgb", "depth"], batch_size=2, num_blocks=3, size=(12, 16), crop_scale=(0.3, 0.6), seed=5
        )
        batch = next(iter(loader))
        # Depth is 1 + x + y + frame: within one clip, consecutive frames differ by exactly 1
        # everywhere only if they were cropped by the same window.
        d = batch["depth"][:, :, 0, 0]
        np.testing.assert_allclose(np.diff(d, axis=1), 1.0)

    def test_rgb_output_matches_load_frame(self, tartanair: Path) -> None:
        ds = _loader.Dataset(tartanair, trajectories=["office/Easy/P000"])
        batch = next(iter(_loader.ClipLoader(ds, modalities=["rgb"], batch_size=1, size=(12, 16), shuffle=False)))
        frame = int(batch["frames"][0, 1, 0])
        expected = _loader.load_frame(ds.stream_files(0, "rgb")[frame], "image", (12, 16))
        np.testing.assert_array_equal(batch["rgb"][0, 1, :, 0], expected)
