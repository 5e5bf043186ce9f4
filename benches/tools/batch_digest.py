"""A digest of the first batches of a fixed-seed loader, one line per configuration, to check that
two builds of the extension give the same bits (a change meant to be faster only). Run it with
each build's ``python/`` first on ``PYTHONPATH`` and compare the lines:

    python benches/tools/batch_digest.py
    PYTHONPATH=/path/to/other/build/python python benches/tools/batch_digest.py

Reads the loader benchmark's set (``python benches/loader_vs_torch.py`` writes it).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

from compass import _loader

sys.path.insert(0, str(Path(__file__).parent))
from common import add_data_flag  # noqa: E402

CONFIGS = {
    "plain": {},
    "augmented": {"crop_scale": (0.5, 1.0), "hflip": 0.5, "color_jitter": (0.3, 0.3, 0.3), "depth_mode": "min"},
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_flag(p)
    p.add_argument("--batches", type=int, default=4, help="batches hashed per configuration")
    p.add_argument("--size", type=int, default=96, help="output size (square)")
    args = p.parse_args()
    ds = _loader.Dataset(args.data, modalities=["rgb", "depth", "flow"])
    for name, extra in CONFIGS.items():
        loader = _loader.ClipLoader(ds, modalities=["rgb", "depth", "flow"], batch_size=4, num_blocks=4, size=(args.size, args.size),
                                    num_threads=2, seed=7, **extra)
        digest = hashlib.sha256()
        for i, batch in enumerate(loader):
            if i == args.batches:
                break
            for key in sorted(batch):
                value = batch[key]
                if hasattr(value, "tobytes"):
                    digest.update(key.encode() + value.tobytes())
        loader.close()
        print(f"{name}: {digest.hexdigest()[:32]}")
    print(f"extension: {_loader.__file__}")


if __name__ == "__main__":
    main()
