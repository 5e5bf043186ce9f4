"""One list of loader settings per language: the Rust table (rust/src/python/settings.rs) reads
``ClipLoader``'s settings and writes ``loader_defaults()``; ``compass.data.LoaderConfig`` holds the
same names and defaults; this fails when it drifts."""

from __future__ import annotations

import ast
import dataclasses
import inspect
from pathlib import Path
from typing import Any

import pytest

import compass
from compass import _loader
from compass.data import LoaderConfig
from compass.errors import LoaderConfigError

RUST = _loader.loader_defaults()


def _normal(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def test_clip_loader_takes_one_settings_mapping() -> None:
    """The binding's signature lists no setting: they come as one mapping (and keywords), read
    through the Rust table that `loader_defaults()` also writes."""
    params = inspect.signature(_loader.ClipLoader).parameters
    assert [p.kind for p in params.values()] == [inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_ONLY,
                                                 inspect.Parameter.VAR_KEYWORD]
    assert RUST["modalities"] == ["rgb", "depth", "flow"] and "batch_size" in RUST


def test_every_setting_the_table_writes_it_reads_back() -> None:
    _loader.check_settings(RUST)
    _loader.check_settings(LoaderConfig().settings())


def test_an_unknown_setting_is_refused_with_the_known_ones() -> None:
    with pytest.raises(LoaderConfigError, match="unknown loader setting .batchsize. .known: .*batch_size"):
        _loader.check_settings({"batchsize": 8})


def test_loader_config_takes_the_rust_defaults() -> None:
    fields = {f.name: f.default for f in dataclasses.fields(LoaderConfig)}
    assert set(fields) == set(RUST)
    for name, value in fields.items():
        assert _normal(value) == _normal(RUST[name]), name
    assert LoaderConfig().settings().keys() == set(RUST)


def test_the_dataset_defaults_agree_in_the_extension_the_stub_and_open_dataset() -> None:
    """`Dataset`'s keyword defaults are written in Rust (its signature), in the stub and in
    `compass.data.open_dataset`; this fails when one drifts."""
    from compass.data.loader import open_dataset

    native = {k: p.default for k, p in inspect.signature(_loader.Dataset).parameters.items() if k != "root"}
    ours = {k: p.default for k, p in inspect.signature(open_dataset).parameters.items() if k != "root"}
    assert set(ours) == set(native) - {"manifest"}  # a manifest in memory is the clip batches' own path
    for name, value in ours.items():
        assert value == native[name], name
    tree = ast.parse((Path(compass.__file__).parent / "_loader.pyi").read_text())
    dataset = next(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == "Dataset")
    new = next(n for n in dataset.body if isinstance(n, ast.FunctionDef) and n.name == "__new__")
    names = [a.arg for a in new.args.args][2:]  # after cls and root
    stub = dict(zip(names, (ast.literal_eval(d) for d in new.args.defaults)))
    assert stub == native
