"""One dialect for every command line, checked over all of them: ``--help`` prints and names
``--quiet``; a bad path and a bad value are one line naming it, exit 2, no traceback; ``--quiet``
prints a few lines; ``--config`` repeats a run's settings; ``--out`` names a folder."""

from __future__ import annotations

import contextlib
import importlib
import io
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest

# (module, the arguments before the flags) of every command.
COMMANDS = [
    ("compass.pretrain", []), ("compass.finetune", ["racing"]), ("compass.finetune", ["drone"]),
    ("compass.finetune", ["vo"]), ("compass.finetune", ["evaluate"]), ("compass.finetune", ["predict"]),
    ("compass.finetune", ["export"]), ("compass.export", []), ("compass.eval", ["kitti"]),
    ("compass.experiments", []), ("compass.synth", ["tartanair"]), ("compass.synth", ["racing"]),
    ("compass.data.verify", []), ("compass.data.flow", []), ("compass.data.prepare", []), ("compass.features", []),
]
# A call of each with a path that does not exist (the flags each needs besides).
BAD_PATH = {
    "compass.pretrain": ["--data", "/nonexistent/x", "--out", "{tmp}/o"],
    "compass.finetune racing": ["--data", "/nonexistent/x", "--out", "{tmp}/o"],
    "compass.finetune drone": ["--data", "/nonexistent/x", "--out", "{tmp}/o"],
    "compass.finetune vo": ["--data", "/nonexistent/x", "--out", "{tmp}/o"],
    "compass.finetune evaluate": ["--checkpoint", "/nonexistent/x", "--data", "/nonexistent/y"],
    "compass.finetune predict": ["--checkpoint", "/nonexistent/x", "--data", "/nonexistent/y"],
    "compass.finetune export": ["--checkpoint", "/nonexistent/x", "--out", "{tmp}/o"],
    "compass.export": ["--checkpoint", "/nonexistent/x", "--out", "{tmp}/o"],
    "compass.eval kitti": ["/nonexistent/gt.txt", "/nonexistent/est.txt"],
    "compass.data.verify": ["/nonexistent/x"],
    "compass.data.flow": ["/nonexistent/x"],
    "compass.data.prepare": ["/nonexistent/x", "--out", "{tmp}/o", "--size", "8x8"],
    "compass.features": ["/nonexistent/x", "/nonexistent/y", "--out", "{tmp}/o"],
}
# A call of each with a bad value.
BAD_VALUE = {
    "compass.pretrain": ["--batch-size", "-3"],
    "compass.finetune racing": ["--data", "d", "--out", "o", "--epochs", "zero"],
    "compass.finetune vo": ["--data", "d", "--out", "o", "--steps", "0"],
    "compass.eval kitti": ["a", "b", "--max-diff", "-1"],
    "compass.experiments": ["evidence-probe", "--world-seeds", "x"],
    "compass.synth tartanair": ["--out", "o", "--frames", "-2"],
    "compass.data.flow": ["d", "--threads", "-1"],
    "compass.data.prepare": ["d", "--max-gb", "-1", "--out", "o", "--size", "8x8"],
    "compass.features": ["c", "d", "--out", "o", "--batch-size", "0"],
}


MAINS = {"compass.pretrain": "compass.pretrain", "compass.finetune": "compass.finetune.__main__",
         "compass.export": "compass.export", "compass.eval": "compass.eval",
         "compass.experiments": "compass.experiments.__main__", "compass.synth": "compass.synth.__main__",
         "compass.data.verify": "compass.data.verify", "compass.data.flow": "compass.data.flow",
         "compass.data.prepare": "compass.data.prepare", "compass.features": "compass.features"}


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def _run(module: str, args: list[str], tmp: Path) -> Result:
    """`python -m module args`, in this process (an exception escaping main is a traceback a
    user would see: it fails the test)."""
    main = importlib.import_module(MAINS[module]).main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            code = main([a.format(tmp=tmp) for a in args])
        except SystemExit as e:
            code = int(e.code or 0)
    return Result(int(code or 0), out.getvalue(), err.getvalue())


def _name(module: str, sub: list[str]) -> str:
    return " ".join([module, *sub])


@pytest.mark.parametrize("module, sub", COMMANDS, ids=[_name(m, s) for m, s in COMMANDS])
def test_help_prints_and_names_quiet(module: str, sub: list[str], tmp_path: Path) -> None:
    r = _run(module, [*sub, "--help"], tmp_path)
    assert r.returncode == 0 and "usage:" in r.stdout and "--quiet" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("name", sorted(BAD_PATH))
def test_a_bad_path_is_one_line_naming_it(name: str, tmp_path: Path) -> None:
    module, *sub = name.split()
    r = _run(module, [*sub, *BAD_PATH[name]], tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "/nonexistent/" in lines[0], r.stderr
    assert "Traceback" not in r.stderr and lines[0].startswith(f"{module.split('.')[0]}."), lines


@pytest.mark.parametrize("name", sorted(BAD_VALUE))
def test_a_bad_value_is_one_line_naming_the_flag(name: str, tmp_path: Path) -> None:
    module, *sub = name.split()
    r = _run(module, [*sub, *BAD_VALUE[name]], tmp_path)
    lines = r.stderr.strip().splitlines()
    flag = next(a for a in BAD_VALUE[name] if a.startswith("--") and a not in ("--data", "--out"))
    assert r.returncode == 2 and len(lines) == 1 and flag in lines[0] and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("name", sorted(BAD_PATH))
def test_an_abbreviated_flag_is_refused(name: str, tmp_path: Path) -> None:
    """argparse would take ``--qui`` for ``--quiet`` (and ``--max-step`` for ``--max-steps``):
    every command takes a flag only whole."""
    module, *sub = name.split()
    r = _run(module, [*sub, *BAD_PATH[name], "--qui"], tmp_path)
    assert r.returncode == 2 and "unrecognized arguments: --qui" in r.stderr, r.stderr


def test_a_misspelt_stream_is_an_unknown_name_not_a_missing_stream(tmp_path: Path) -> None:
    r = _run("compass.pretrain", ["--spatial", "rgb,dpeth", "--out", "{tmp}/o"], tmp_path)
    assert r.returncode == 2 and "--spatial: unknown stream(s) dpeth" in r.stderr and "known: rgb" in r.stderr, r.stderr


def test_an_unwritable_out_is_one_line(tmp_path: Path) -> None:
    gt = tmp_path / "gt.txt"
    gt.write_text("".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(30)))
    (tmp_path / "file").write_text("")
    r = _run("compass.eval", ["kitti", str(gt), str(gt), "--out", str(tmp_path / "file" / "sub")], tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def test_quiet_runs_print_a_few_lines_and_config_repeats_a_run(tartanair: Path, tmp_path: Path) -> None:
    """pretrain --quiet: the start line and the result; --config OUT/config.json repeats the
    run's settings exactly (flags given override)."""
    first = tmp_path / "first"
    base = ["--data", str(tartanair), "--max-steps", "2", "--size", "32x32", "--width", "0.125", "--blocks", "3",
            "--batch-size", "2", "--probe-every", "0", "--quiet"]
    r = _run("compass.pretrain", [*base, "--out", str(first)], tmp_path)
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.strip().splitlines()) <= 4, r.stdout
    again = tmp_path / "again"
    r = _run("compass.pretrain", ["--config", str(first / "config.json"), "--out", str(again), "--quiet"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads((again / "config.json").read_text()) == json.loads((first / "config.json").read_text())
    other = tmp_path / "other"
    r = _run("compass.pretrain", ["--config", str(first / "config.json"), "--out", str(other), "--seed", "5", "--quiet"],
             tmp_path)
    assert r.returncode == 0 and json.loads((other / "config.json").read_text())["seed"] == 5, r.stderr
    # --init starts a fresh run from those weights (a different seed's initialisation is overwritten).
    init = tmp_path / "init"
    r = _run("compass.pretrain", [*base, "--out", str(init), "--init", str(first), "--seed", "9", "--max-steps", "1"],
             tmp_path)
    assert r.returncode == 0 and "initialised from" in r.stdout, r.stderr


def test_the_pretrained_encoder_in_two_lines(tartanair: Path, tmp_path: Path) -> None:
    """The README's two lines load a pretraining run's encoder."""
    import torch

    from dataclasses import replace

    from compass import encode, load_encoder
    from compass.config import PRESET_CONFIGS
    from compass.pretrain import train

    cfg = PRESET_CONFIGS["cpu"]
    cfg = replace(cfg, width=0.125, probe_every=0, data=replace(cfg.data, root=str(tartanair), loader=replace(
        cfg.data.loader, size=(32, 32), num_blocks=3, batch_size=2, cache_bytes=0)),
        optim=replace(cfg.optim, max_steps=1))
    train(cfg, tmp_path / "run", progress=False)
    encoder, width = load_encoder(tmp_path / "run", "rgb")
    assert width == 0.125 and encoder(torch.zeros(1, 3, 1, 32, 32)).shape[1] == getattr(encoder, "feature_dim")
    # The encoder carries what its input must be, from the run's settings; encode applies it.
    contract = encoder.contract
    assert contract.size == (32, 32) and contract.num_features == encoder.feature_dim
    depth, _ = load_encoder(tmp_path / "run", "depth")
    assert (depth.contract.depth_scale, depth.contract.depth_max) == (cfg.data.loader.depth_scale, cfg.data.loader.depth_max)
    frames = torch.randint(0, 256, (2, 1, 32, 32, 3), dtype=torch.uint8)
    features = encode(encoder, frames)
    assert features.shape == (2, contract.num_features)
