"""Inputs that once took the process down or stopped it forever: each is now an error that names
the file (or the argument) and the limit, and the process goes on."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from compass import _loader
from compass.errors import InvalidDataError, LayoutError, LoaderConfigError, LoaderError

P0 = "office/Easy/P000"


def lying_png(width: int, height: int) -> bytes:
    """A valid 1x1 RGB PNG (69 bytes) whose header claims `width` x `height`."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00\x01\x02\x03")) + chunk(b"IEND", b"")


def loader(root: Path, modalities: list[str], **kw: object) -> _loader.ClipLoader:
    ds = _loader.Dataset(root, trajectories=[P0])
    return _loader.ClipLoader(ds, modalities=modalities, batch_size=1, num_blocks=2, shuffle=False, size=(8, 8), **kw)  # type: ignore[arg-type]


def test_a_png_header_claiming_a_huge_image_is_an_error_not_an_abort(tartanair_copy: Path) -> None:
    path = tartanair_copy / P0 / "image_left/000002_left.png"
    path.write_bytes(lying_png(100_000, 100_000))
    with pytest.raises(InvalidDataError, match=r"000002_left\.png.*100000x100000x3.*COMPASS_MAX_FRAME_BYTES"):
        list(loader(tartanair_copy, ["rgb"]))
    skipping = loader(tartanair_copy, ["rgb"], on_error="skip")
    batches = list(skipping)
    assert sum(b["skipped"] for b in batches) == 1 and len(batches) == 4


def test_an_npy_shape_whose_product_overflows_names_the_file(tartanair_copy: Path) -> None:
    path = tartanair_copy / P0 / "depth_left/000000_left_depth.npy"
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (4611686018427387904, 8), }".ljust(117) + "\n"
    path.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + b"\x00" * 64)
    with pytest.raises(InvalidDataError) as info:
        list(loader(tartanair_copy, ["depth"]))
    assert "000000_left_depth.npy" in str(info.value) and "internal" not in str(info.value)


def test_an_rgb_frame_of_another_size_mid_sequence(tartanair_copy: Path) -> None:
    import cv2

    cv2.imwrite(str(tartanair_copy / P0 / "image_left/000003_left.png"), np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(InvalidDataError, match=r"000003_left\.png.*48x64.*24x32"):
        list(loader(tartanair_copy, ["rgb"]))


def test_a_depth_frame_of_another_size_than_the_rgb_is_refused(tartanair_copy: Path) -> None:
    np.save(tartanair_copy / P0 / "depth_left/000002_left_depth.npy", np.ones((12, 16), np.float32))
    with pytest.raises(InvalidDataError, match=r"000002_left_depth\.npy.*depth frame is 12x16.*24x32"):
        list(loader(tartanair_copy, ["rgb", "depth"]))


def test_manifest_rgb_of_another_size_is_refused_without_intrinsics(tmp_path: Path) -> None:
    import cv2

    for i, (h, w) in enumerate([(24, 32), (24, 32), (48, 64)]):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((h, w, 3), np.uint8))
    manifest = {"version": 1, "trajectories": [{"id": "t", "streams": {
        "rgb": {"kind": "image", "files": ["0.png", "1.png", "2.png"], "timestamps": [0.0, 0.1, 0.2]}}}]}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    ds = _loader.Dataset(tmp_path)
    with pytest.raises(InvalidDataError, match=r"2\.png.*48x64.*24x32"):
        list(_loader.ClipLoader(ds, modalities=["rgb"], batch_size=1, num_blocks=1, shuffle=False, size=(8, 8)))


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")
def test_a_named_pipe_or_a_link_to_dev_zero_is_refused_without_hanging(tartanair_copy: Path) -> None:
    traj = tartanair_copy / P0
    pipe = traj / "image_left/000001_left.png"
    pipe.unlink()
    os.mkfifo(pipe)
    zero = traj / "depth_left/000001_left_depth.npy"
    zero.unlink()
    zero.symlink_to("/dev/zero")
    # In a child process, so that a regression hangs (and fails) only it.
    script = (
        "import sys; from compass import _loader\n"
        "ds = _loader.Dataset(sys.argv[1], trajectories=['office/Easy/P000'])\n"
        "for m in ('rgb', 'depth'):\n"
        "    try:\n"
        "        list(_loader.ClipLoader(ds, modalities=[m], batch_size=1, num_blocks=2, shuffle=False, size=(8, 8)))\n"
        "    except Exception as e:\n"
        "        print(type(e).__name__, e)\n"
    )
    out = subprocess.run([sys.executable, "-c", script, str(tartanair_copy)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 2, out.stdout
    assert "000001_left.png" in lines[0] and "not a regular file" in lines[0]
    assert "000001_left_depth.npy" in lines[1] and "not a regular file" in lines[1]


def test_manifest_paths_outside_the_dataset_are_refused(tmp_path: Path) -> None:
    (tmp_path / "data").mkdir()
    manifest = {"version": 1, "trajectories": [{"id": "t", "streams": {
        "rgb": {"kind": "image", "files": ["../outside.png", "b.png"], "timestamps": [0.0, 0.1]}}}]}
    (tmp_path / "data/manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(LayoutError, match=r"manifest\.json.*\.\./outside\.png.*outside"):
        _loader.Dataset(tmp_path / "data")


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"size": (100_000, 100_000)}, "size"),
        ({"depth_scale": float("inf")}, "depth_scale"),
        ({"flow_scale": float("nan")}, "flow_scale"),
        ({"depth_max": -1.0}, "depth_max"),
        ({"tolerance": -1.0}, "tolerance"),
        ({"num_threads": 1000}, "num_threads"),
        ({"batch_size": 4096, "size": (4096, 4096)}, "batch"),
    ],
)
def test_bad_values_are_refused_at_construction_with_their_name(tartanair: Path, kwargs: dict[str, object], name: str) -> None:
    ds = _loader.Dataset(tartanair)
    args = {"batch_size": 1, "num_blocks": 2, "size": (8, 8), **kwargs}
    with pytest.raises(LoaderConfigError, match=name):
        _loader.ClipLoader(ds, modalities=["rgb", "depth", "flow"], **args)  # type: ignore[arg-type]


@pytest.mark.parametrize(("name", "value", "what"), [
    ("batch_size", -1, "an integer >= 0"), ("seed", -5, "an integer >= 0"), ("size", (8, -8), "pair"),
    ("hflip", "half", "a number"), ("modalities", "rgb", "a list of stream names"), ("tolerance", "x", "None or a number"),
    ("shuffle", 1, "True or False"), ("align", "closest", "'nearest'"),
])
def test_wrong_types_and_negative_integers_name_their_argument(tartanair: Path, name: str, value: object, what: str) -> None:
    ds = _loader.Dataset(tartanair)
    with pytest.raises(LoaderConfigError, match=f"{name} must be .*{what}"):
        _loader.ClipLoader(ds, {name: value})


def test_hard_negatives_must_be_distinct(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)  # 13 frames per trajectory
    # Clips of 2 frames: each has at most 9 non-overlapping starts at distance >= 2.
    ok = _loader.ClipLoader(ds, modalities=["rgb"], batch_size=2, num_blocks=2, size=(8, 8), hard_negatives=3, shuffle=False)
    for batch in ok:
        for negs in batch["neg_frames"][:, :, 0, 0]:
            assert len(set(negs.tolist())) == 3
    with pytest.raises(LoaderError, match="without a hard negative"):
        _loader.ClipLoader(ds, modalities=["rgb"], batch_size=2, num_blocks=2, size=(8, 8), hard_negatives=20)


@pytest.mark.parametrize(
    ("field", "value"),
    [("batch_size", 0), ("batch_size", -1), ("num_threads", -2), ("size", (8, -8)), ("crop_scale", (0.0, 1.0)),
     ("hflip", 2.0), ("depth_scale", float("inf")), ("flow_scale", float("nan")), ("depth_max", -1.0),
     ("tolerance", -1.0), ("align", "closest"), ("on_error", "ignore"), ("rank", 3), ("modalities", ())],
)
def test_loader_config_check_names_the_bad_field_before_any_data(field: str, value: object) -> None:
    from compass.data import LoaderConfig

    with pytest.raises(LoaderConfigError, match=field):
        LoaderConfig(**{field: value}).check()  # type: ignore[arg-type]


def test_internal_errors_are_their_own_class() -> None:
    import compass
    from compass.errors import InternalError

    assert issubclass(InternalError, LoaderError) and issubclass(InternalError, RuntimeError)
    assert compass.InternalError is InternalError


def test_a_cache_folder_without_the_space_is_an_error_naming_it_not_sigbus(tartanair: Path, tmp_path: Path) -> None:
    """The mapped cache file is reserved up front: a budget the disk cannot hold fails at
    construction (a sparse file would have been SIGBUS at the first write past the free space)."""
    from compass.errors import LoaderIOError

    ds = _loader.Dataset(tartanair)
    with pytest.raises(LoaderIOError, match=f"{tmp_path}.*cannot reserve {1 << 60} bytes for the frame cache"):
        _loader.ClipLoader(ds, modalities=["rgb"], batch_size=1, size=(8, 8), cache_bytes=1 << 60, cache_dir=str(tmp_path))
    assert list(tmp_path.iterdir()) == []
    ok = _loader.ClipLoader(ds, modalities=["rgb"], batch_size=1, size=(8, 8), cache_bytes=1 << 20, cache_dir=str(tmp_path))
    assert sum(1 for _ in ok) == len(ok)


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_AS")
def test_a_batch_that_cannot_be_allocated_is_an_error_naming_its_size_not_an_abort(tartanair: Path) -> None:
    """Under an address-space limit of 2 GiB, a batch of 2500x2500 frames (3 GB, within every setting's
    limits) is refused with its size instead of the allocator aborting the process."""
    script = (
        "import resource, sys\n"
        "from compass import _loader\n"
        "from compass.errors import LoaderConfigError\n"
        f"ds = _loader.Dataset({str(tartanair)!r})\n"
        "resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))\n"
        "try:\n"
        "    _loader.ClipLoader(ds, modalities=['rgb', 'depth', 'flow'], batch_size=8, num_blocks=4, size=(2500, 2500), num_threads=1)\n"
        "except LoaderConfigError as e:\n"
        "    print(e)\n"
        "    sys.exit(3)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 3, (out.returncode, out.stderr[-2000:])
    assert "cannot allocate a batch array of" in out.stdout and "out of memory" in out.stdout
