"""Reliability: one writer per run folder, checkpoints that prove themselves (a digest, finite
values, a fit to the model and the loader) and fall back to the previous good one, a loss that
turns non-finite stops the run, and a signal stops it with a checkpoint that resumes exactly."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from compass.pretrain import main
from compass.runs import RunFolder
from compass.utils.files import read_csv_numbers

TINY = ["--size", "32x32", "--width", "0.125", "--batch-size", "2", "--blocks", "3", "--threads", "1", "--quiet",
        "--probe-every", "0"]


def _losses(out: Path) -> list[tuple[int, float]]:
    return [(int(r["step"]), r["loss"]) for r in read_csv_numbers(out / "metrics.csv")]


@pytest.fixture(scope="module")
def reference_run(tartanair: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reliability") / "full"
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "6", "--save-every", "2", *TINY]) == 0
    return out


def test_a_second_writer_is_refused_with_the_holders_pid(tmp_path: Path) -> None:
    first = RunFolder(tmp_path / "run", "step", {"a": 1})
    first.begin(0, fresh=True)
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])  # a live PID that is not ours
    try:
        second = RunFolder(tmp_path / "run", "step", {"a": 1})
        with pytest.raises(ValueError, match=rf"PID {os.getpid()}"):
            second.begin(0, fresh=True)
        first.close()
        second.begin(0, fresh=False)  # free again once the holder lets go
        second.close()
    finally:
        holder.kill()


def _damage(folder: Path, kind: str) -> str:
    """Damages checkpoint 6 of a reference run in one way; returns what the log must name."""
    weights, sidecar, state = (folder / f"step_0000006.{ext}" for ext in ("safetensors", "json", "state.pt"))
    if kind == "bit flip in the weights":
        data = bytearray(weights.read_bytes())
        data[-5] ^= 0x10
        weights.write_bytes(bytes(data))
        return "SHA-256"
    if kind == "bit flip in the state":
        data = bytearray(state.read_bytes())
        data[len(data) // 2] ^= 0x01
        state.write_bytes(bytes(data))
        return "step_0000006.state.pt"
    tensors = load_file(str(weights))
    meta = json.loads(sidecar.read_text())
    if kind == "NaN weight":
        name = next(k for k, v in tensors.items() if v.is_floating_point())
        tensors[name] = tensors[name].clone()
        tensors[name].view(-1)[0] = float("nan")
        expect = "NaN or inf"
    elif kind == "renamed key":
        name = next(iter(tensors))
        tensors[name + "_renamed"] = tensors.pop(name)
        expect = "does not fit the model"
    else:  # shape mismatch
        name = next(k for k, v in tensors.items() if v.ndim >= 2)
        tensors[name] = torch.zeros(1, *tensors[name].shape[1:])
        expect = "does not fit the model"
    save_file(tensors, str(weights))
    meta.pop("weights_sha256", None)  # as an older release wrote it: only the contents can tell
    sidecar.write_text(json.dumps(meta))
    return expect


@pytest.mark.parametrize("kind", ["bit flip in the weights", "bit flip in the state", "NaN weight", "renamed key",
                                  "shape mismatch"])
def test_a_checkpoint_that_cannot_be_used_falls_back_to_the_previous(
        tartanair: Path, reference_run: Path, tmp_path: Path, kind: str, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    shutil.copytree(reference_run, out)
    expect = _damage(out / "checkpoints", kind)
    capsys.readouterr()
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "6", "--save-every", "2", *TINY]) == 0
    printed = capsys.readouterr().out
    assert "skipping checkpoint step 6" in printed and expect in printed and "resumed from step 4" in printed, printed
    assert _losses(out) == _losses(reference_run)  # steps 5 and 6 trained again, to the same losses


def test_a_bad_loader_position_falls_back(tartanair: Path, reference_run: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    shutil.copytree(reference_run, out)
    state_file = out / "checkpoints" / "step_0000006.state.pt"
    state = torch.load(state_file, weights_only=True)
    state["loader"] = {"epoch": 0, "batch": 10**6}
    torch.save(state, state_file)
    meta_file = out / "checkpoints" / "step_0000006.json"
    meta = json.loads(meta_file.read_text())
    meta.pop("state_sha256")
    meta_file.write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "6", "--save-every", "2", *TINY]) == 0
    printed = capsys.readouterr().out
    assert "skipping checkpoint step 6" in printed and "does not fit this run" in printed, printed
    assert _losses(out) == _losses(reference_run)


def test_a_non_finite_loss_stops_the_run_and_saves_nothing_after(tartanair: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "2", "--save-every", "1", *TINY]) == 0
    weights = out / "checkpoints" / "step_0000002.safetensors"
    tensors = load_file(str(weights))
    for k, v in tensors.items():
        if v.is_floating_point() and "encoders.rgb" in k:
            tensors[k] = torch.full_like(v, 1e30)
    save_file(tensors, str(weights))
    meta = json.loads(weights.with_suffix(".json").read_text())
    meta.pop("weights_sha256")
    weights.with_suffix(".json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "4", "--save-every", "1", *TINY]) == 2
    err = capsys.readouterr().err
    assert "the loss is" in err and len(err.strip().splitlines()) == 1, err
    assert not (out / "checkpoints" / "step_0000003.safetensors").exists()


def test_sigterm_writes_a_checkpoint_and_the_run_resumes_exactly(tartanair: Path, tmp_path: Path) -> None:
    out, reference = tmp_path / "run", tmp_path / "reference"

    def command(folder: Path) -> list[str]:
        return [sys.executable, "-m", "compass.pretrain", "--data", str(tartanair), "--out", str(folder), "--max-steps",
                "6", "--save-every", "2", *TINY]

    args = command(out)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # both runs at one thread: another count is other arithmetic
    assert subprocess.run(command(reference), capture_output=True, env=env, timeout=300).returncode == 0
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 120
    while not (out / "metrics.csv").is_file() or len(_losses(out)) < 1:  # mid-run: a step is done
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal arrived")
    assert proc.returncode == 128 + signal.SIGTERM and "SIGTERM: stopped after step" in err and "again" in err, err
    stopped = int(err.split("stopped after step ")[1].split()[0])
    assert (out / "checkpoints" / f"step_{stopped:07d}.safetensors").is_file()
    assert (out / "loss_curves.png").is_file()  # the curves so far, at the stop
    done = subprocess.run(args, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert _losses(out) == _losses(reference)


def test_archives_are_bounded_and_confined(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A zip bomb, a huge declared image, a non-zip archive, a path outside the set and a
    deeply nested annotation file are each one error naming the file."""
    import zipfile

    import cv2
    import numpy as np

    from compass.data.annotations import read_video_annotations
    from compass.data.clips import _ZIPS, read_image
    from compass.errors import LoaderError

    _ZIPS.clear()
    root = tmp_path / "set"
    root.mkdir()
    with zipfile.ZipFile(root / "bomb.zip", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("big.png", b"\0" * (4 << 20))  # 4 MB of zeros, a few KB compressed
    monkeypatch.setenv("COMPASS_MAX_FILE_BYTES", str(1 << 20))
    with pytest.raises(LoaderError, match=r"bomb.zip@big.png.*over the limit"):
        read_image(root, "bomb.zip@big.png")
    monkeypatch.delenv("COMPASS_MAX_FILE_BYTES")
    ok, png = cv2.imencode(".png", np.zeros((600, 800, 3), np.uint8))
    with zipfile.ZipFile(root / "wide.zip", "w") as z:
        z.writestr("wide.png", png.tobytes())
    monkeypatch.setenv("COMPASS_MAX_FRAME_BYTES", str(100_000))
    with pytest.raises(LoaderError, match=r"wide.zip@wide.png: a 800x600 image"):
        read_image(root, "wide.zip@wide.png")
    (root / "fake.zip").write_bytes(b"not a zip at all")
    with pytest.raises(LoaderError, match=r"fake.zip: not a readable zip"):
        read_image(root, "fake.zip@x.png")
    outside = tmp_path / "outside.zip"
    outside.write_bytes((root / "wide.zip").read_bytes())
    for rel in (str(outside) + "@wide.png", "../outside.zip@wide.png"):
        with pytest.raises(LoaderError, match="outside the set's folder"):
            read_image(root, rel)
    deep = root / "deep_ann.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(LoaderError, match="deep_ann.json: nested too deeply"):
        read_video_annotations(deep, "steering")


def test_the_kitti_evaluator_refuses_absurd_values_with_file_and_line(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    from compass.eval import main as eval_main

    good = "".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(20))
    (tmp_path / "gt.txt").write_text(good)
    for value, name in (("1e308", "huge.txt"), ("nan", "nan.txt")):
        lines = good.splitlines()
        lines[7] = f"1 0 0 {value} 0 1 0 0 0 0 1 0"
        (tmp_path / name).write_text("\n".join(lines) + "\n")
        started = time.monotonic()
        assert eval_main(["kitti", str(tmp_path / "gt.txt"), str(tmp_path / name)]) == 2
        assert time.monotonic() - started < 10
        err = capsys.readouterr().err
        assert f"{name}:8:" in err and len(err.strip().splitlines()) == 1, err
    with pytest.raises(SystemExit):
        eval_main(["kitti", str(tmp_path / "gt.txt"), str(tmp_path / "gt.txt"), "--rpe-pairs", "1000000000"])
    assert "--rpe-pairs" in capsys.readouterr().err


def test_a_failed_checkpoint_write_is_an_os_error_naming_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import compass.checkpoint as ckpt

    def full_disk(*args: object, **kwargs: object) -> None:
        raise RuntimeError("No space left on device (os error 28)")  # what safetensors raises

    monkeypatch.setattr(ckpt, "save_file", full_disk)
    with pytest.raises(OSError, match=r"step_0000003.safetensors: cannot write the checkpoint"):
        ckpt.save_checkpoint(tmp_path, 3, torch.nn.Linear(2, 2), {}, {"step": 3})
    assert not list(tmp_path.iterdir())  # nothing half-written left behind


def test_on_error_skip_writes_what_it_left_out(tartanair_copy: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    broken = next(tartanair_copy.glob("*/Easy/P000/depth_left/000003_left_depth.npy"))
    broken.write_bytes(b"not an npy file")
    out = tmp_path / "run"
    assert main(["--data", str(tartanair_copy), "--out", str(out), "--epochs", "1", "--on-error", "skip", *TINY]) == 0
    log = (out / "skipped.log").read_text()
    assert "000003_left_depth.npy" in log
    assert "skipped.log" in capsys.readouterr().out
