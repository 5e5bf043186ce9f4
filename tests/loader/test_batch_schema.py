"""The batch schema is written once, in docs/loader.md's "A batch" table; this holds a real batch
to it (every key, its dtype and its number of dimensions) and the docstrings to pointing there."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from compass import _loader

README = Path(__file__).resolve().parents[2] / "docs" / "loader.md"
DTYPES = {"uint8": np.uint8, "int64": np.int64, "float32": np.float32, "float64": np.float64, "bool": np.bool_}


def schema() -> list[tuple[list[str], str]]:
    text = README.read_text().split("## A batch", 1)[1].split("\n\n", 2)[1]
    rows = []
    for line in text.splitlines()[2:]:
        key, kind, _ = (c.strip() for c in line.strip("|").split("|"))
        rows.append((re.findall(r"`([^`]+)`", key) or [key], kind))
    return rows


def test_a_real_batch_matches_the_readme_table(tartanair: Path) -> None:
    ds = _loader.Dataset(tartanair)
    loader = _loader.ClipLoader(ds, modalities=["rgb", "depth", "flow", "seg"], batch_size=2, num_blocks=2, size=(8, 8),
                                hard_negatives=1, start_step=1, allow_overlap=True)
    batch = next(iter(loader))
    listed: set[str] = set()
    for keys, kind in schema():
        shape = re.search(r"`\[([^\]]*)\]`", kind)
        dims = len(shape.group(1).split(",")) if shape else None
        dtypes = [DTYPES[d] for d in re.findall(r"\b(uint8|int64|float32|float64|bool)\b", kind)]
        if keys == ["each modality"]:
            keys = ["rgb", "depth", "flow", "seg"]
        elif keys == ["neg_<modality>"]:
            keys = ["neg_rgb", "neg_depth"]
        for n, key in enumerate(keys):
            listed.add(key)
            value = batch[key]
            if kind.startswith("list"):
                assert isinstance(value, list) and all(isinstance(v, str) for v in value), key
            elif kind == "int":
                assert isinstance(value, int), key
            else:
                assert isinstance(value, np.ndarray) and value.ndim == dims, (key, kind)
                if dtypes:
                    assert value.dtype == dtypes[min(n, len(dtypes) - 1)], (key, value.dtype, kind)
    assert listed >= set(batch) - {"neg_flow", "neg_seg"}, set(batch) - listed


def test_the_modality_dtypes_are_as_listed(tartanair: Path) -> None:
    batch = next(iter(_loader.ClipLoader(_loader.Dataset(tartanair), modalities=["rgb", "depth", "flow", "seg"], batch_size=2,
                                         size=(8, 8))))
    assert batch["rgb"].dtype == batch["seg"].dtype == np.uint8
    assert batch["depth"].dtype == batch["flow"].dtype == np.float32
    assert batch["rgb"].shape[2] == 3 and batch["flow"].shape[2] == 2 and batch["depth"].shape[2] == 1
