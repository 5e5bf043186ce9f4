"""Every command line refuses a bad number at parsing, naming the flag."""

from __future__ import annotations

import importlib

import pytest

CASES = [
    ("compass.pretrain", ["--batch-size", "0"], "--batch-size"),
    ("compass.pretrain", ["--lr", "-1e-3"], "--lr"),
    ("compass.pretrain", ["--width", "nan"], "--width"),
    ("compass.pretrain", ["--threads", "-1"], "--threads"),
    ("compass.finetune.__main__", ["drone", "--data", "d", "--out", "o", "--data-fraction", "1.5"], "--data-fraction"),
    ("compass.finetune.__main__", ["racing", "--data", "d", "--out", "o", "--repeats", "0"], "--repeats"),
    ("compass.finetune.__main__", ["vo", "--data", "d", "--out", "o", "--steps", "x"], "--steps"),
    ("compass.synth.__main__", ["tartanair", "--out", "o", "--frames", "-5"], "--frames"),
    ("compass.eval", ["kitti", "a.txt", "b.txt", "--first", "-1"], "--first"),
]


@pytest.mark.parametrize(("module", "argv", "flag"), CASES)
def test_bad_numbers_are_refused_with_the_flag(module: str, argv: list[str], flag: str, capsys: pytest.CaptureFixture[str]) -> None:
    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert f"argument {flag}" in capsys.readouterr().err
