"""One loader configuration: the Rust core's defaults (``LoaderConfig::default()``) are those of
``ClipLoader``'s keywords, of the stub and of ``compass.data.LoaderConfig``; this fails when one
of them drifts."""

from __future__ import annotations

import ast
import dataclasses
import inspect
from pathlib import Path
from typing import Any

import compass
from compass import _loader
from compass.data import LoaderConfig

RUST = _loader.loader_defaults()


def _normal(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def test_the_keywords_of_clip_loader_are_the_rust_defaults() -> None:
    params = inspect.signature(_loader.ClipLoader).parameters
    keywords = {k: p.default for k, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY}
    assert set(keywords) | {"modalities"} == set(RUST)
    for name, value in keywords.items():
        assert value == _normal(RUST[name]), name  # help() shows these: real values, no Ellipsis


def test_the_stub_states_the_rust_defaults() -> None:
    tree = ast.parse((Path(compass.__file__).parent / "_loader.pyi").read_text())
    loader = next(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == "ClipLoader")
    new = next(n for n in loader.body if isinstance(n, ast.FunctionDef) and n.name == "__new__")
    stub = {a.arg: ast.literal_eval(d) for a, d in zip(new.args.kwonlyargs, new.args.kw_defaults) if d is not None}
    assert set(stub) | {"modalities"} == set(RUST)
    for name, value in stub.items():
        assert value == _normal(RUST[name]), name


def test_loader_config_takes_the_rust_defaults() -> None:
    fields = {f.name: f.default for f in dataclasses.fields(LoaderConfig)}
    assert set(fields) == set(RUST)
    for name, value in fields.items():
        assert _normal(value) == _normal(RUST[name]), name
    assert LoaderConfig().kwargs().keys() == set(RUST) - {"modalities"}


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
