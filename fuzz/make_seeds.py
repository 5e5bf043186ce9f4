"""Writes one small valid input per fuzz target into SEEDS/<target>/, so that the fuzzers start
from real files (a PNG, a JPEG, .npy arrays, pose and calibration text, a manifest)."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import cv2
import numpy as np


def main(out: Path) -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)
    seeds = {
        "decode_png": {"rgb.png": cv2.imencode(".png", image)[1].tobytes(),
                       "gray16.png": cv2.imencode(".png", (image[..., 0].astype(np.uint16) * 257))[1].tobytes()},
        "decode_jpeg": {"rgb.jpg": cv2.imencode(".jpg", image)[1].tobytes()},
        "decode_npy": {},
        "text_files": {"poses": b"\x00" + b"0 0 0 0 0 0 1\n1 0 0 0 0 0.7071 0.7071\n",
                       "kitti": b"\x01" + b"1 0 0 0 0 1 0 0 0 0 1 0\n",
                       "times": b"\x02" + b"0.0\n0.1\n",
                       "calib": b"\x03" + b"P2: 707 0 601 45 0 707 183 0 0 0 1 0\n"},
        "manifest": {"m.json": json.dumps({"version": 1, "trajectories": [{"id": "t", "streams": {
            "rgb": {"kind": "image", "files": ["a.png", "a.png"], "timestamps": [0.0, 0.1]}}}]}).encode()},
    }
    for name, array in (("f32.npy", rng.random((3, 4, 2), dtype=np.float32)), ("u8.npy", image),
                        ("f16.npy", rng.random((2, 3)).astype(np.float16))):
        buf = io.BytesIO()
        np.save(buf, array)
        seeds["decode_npy"][name] = buf.getvalue()
    for target, files in seeds.items():
        (out / target).mkdir(parents=True, exist_ok=True)
        for name, data in files.items():
            (out / target / name).write_bytes(data)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
