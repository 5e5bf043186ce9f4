"""Faults during long runs: damaged newest checkpoints, kills between checkpoints, settings that
change the schedule, full disks, malicious checkpoint files, loader errors mid-epoch."""

from __future__ import annotations

import csv
import errno
import os
import pickle
import shutil
from pathlib import Path

import pytest
import torch

from compass import _loader
from compass import checkpoint as ckpt
from compass.errors import LoaderError
from compass.methods import method_config
from compass.models.graph import MultimodalGraph
from compass.pretrain import main

TINY = ["--size", "32x32", "--width", "0.125", "--batch-size", "2", "--blocks", "3", "--threads", "1", "--quiet", "--probe-every", "0"]


def metrics(out: Path) -> list[tuple[int, float]]:
    return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader((out / "metrics.csv").open())]


@pytest.fixture(scope="module")
def reference_run(tartanair: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six uninterrupted steps, a checkpoint every two."""
    out = tmp_path_factory.mktemp("faults") / "full"
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "6", "--save-every", "2", *TINY]) == 0
    return out


@pytest.mark.parametrize("damage", ["empty weights", "truncated state", "broken sidecar"])
def test_resume_skips_a_damaged_newest_checkpoint_and_metrics_stay_single(
        tartanair: Path, reference_run: Path, tmp_path: Path, damage: str, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    shutil.copytree(reference_run, out)
    folder = out / "checkpoints"
    if damage == "empty weights":
        (folder / "step_0000006.safetensors").write_bytes(b"")
        bad = "step_0000006.safetensors"
    elif damage == "truncated state":
        state = folder / "step_0000006.state.pt"
        state.write_bytes(state.read_bytes()[:100])
        bad = "step_0000006.state.pt"
    else:
        (folder / "step_0000006.json").write_text('{"config": ')
        bad = "step_0000006.json"
    capsys.readouterr()
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "6", "--save-every", "2", *TINY]) == 0
    printed = capsys.readouterr().out
    assert "skipping checkpoint step 6" in printed and bad in printed and "resumed from step 4" in printed
    got, want = metrics(out), metrics(reference_run)
    assert [s for s, _ in got] == [1, 2, 3, 4, 5, 6]
    assert got == want  # steps 5 and 6 trained again, to the same losses


def test_a_kill_between_checkpoints_leaves_metrics_without_duplicates(tartanair: Path, reference_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    shutil.copytree(reference_run, out)
    for f in (out / "checkpoints").glob("step_0000006.*"):
        f.unlink()  # killed after logging step 6, before its checkpoint
    assert len(metrics(out)) == 6
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "6", "--save-every", "2", *TINY]) == 0
    assert metrics(out) == metrics(reference_run)


def test_a_kill_before_the_first_checkpoint_leaves_no_stale_rows(tartanair: Path, reference_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "early"
    shutil.copytree(reference_run, out)
    shutil.rmtree(out / "checkpoints")  # killed after logging, before any checkpoint
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "6", "--save-every", "2", *TINY]) == 0
    assert metrics(out) == metrics(reference_run)


def test_a_resume_that_changes_the_schedule_is_refused(
        tartanair: Path, reference_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "other"
    shutil.copytree(reference_run, out)
    args = ["--data", str(tartanair), "--out", str(out), "--max-steps", "8", *TINY, "--batch-size", "3"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "data.loader.batch_size: 2 there, 3 here" in err  # the data settings are checked first
    assert len(metrics(out)) == 6
    # A finished run asked for no more steps says so.
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "6", "--save-every", "2", *TINY]) == 0
    assert "nothing to train" in capsys.readouterr().out


def test_a_full_disk_leaves_no_partial_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = MultimodalGraph(method_config("rgb", width=0.125))

    def full(*_: object, **__: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(OSError, match=r"step_0000003\.state\.pt.*No space left"):
        ckpt.save_checkpoint(tmp_path, 3, model, {}, {"step": 3})
    assert list(tmp_path.iterdir()) == []
    assert ckpt.latest_step(tmp_path) is None


class _RunsCode:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


def test_no_loading_path_runs_code_from_a_checkpoint(tartanair: Path, tmp_path: Path) -> None:
    from compass.weights import load_encoder

    marker = tmp_path / "pwned"  # as long as "ctrld", so that the pickled bytes can be swapped
    evil = tmp_path / "evil.pth.tar"
    with evil.open("wb") as f:
        pickle.dump({"state_dict": _RunsCode(marker)}, f)
    # The file is really hostile: a plain unpickling runs its command (here a harmless touch).
    control = tmp_path / "ctrld"
    with evil.open("rb") as f:
        pickle.loads(f.read().replace(str(marker).encode(), str(control).encode()))
    assert control.exists()
    with pytest.raises(ckpt.CheckpointError, match="evil.pth.tar"):
        ckpt.import_reference(evil)
    with pytest.raises(ckpt.CheckpointError, match="evil.pth.tar"):
        load_encoder(str(evil), "rgb", 0.125)
    # A training state that would run code, as the newest checkpoint of a run.
    out = tmp_path / "run"
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "2", "--save-every", "1", *TINY]) == 0
    shutil.copy(evil, out / "checkpoints/step_0000002.state.pt")
    with pytest.raises(ckpt.CheckpointError, match="step_0000002.state.pt"):
        ckpt.load_state(out / "checkpoints", 2)
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "2", "--save-every", "1", *TINY]) == 0
    assert not marker.exists()


def test_an_error_in_a_loader_thread_reaches_the_consumer_and_the_loader_starts_again(tartanair_copy: Path) -> None:
    path = tartanair_copy / "office/Easy/P000/image_left/000003_left.png"
    good = path.read_bytes()
    path.write_bytes(b"not a png")
    ds = _loader.Dataset(tartanair_copy, trajectories=["office/Easy/P000"])
    loader = _loader.ClipLoader(ds, modalities=["rgb"], batch_size=1, num_blocks=2, shuffle=False, size=(8, 8), num_threads=2)
    seen = []
    with pytest.raises(LoaderError, match="000003_left.png"):
        for batch in loader:
            seen.append(batch["index"])
    assert seen == [0] and loader.state_dict() == {"epoch": 0, "batch": 1}
    path.write_bytes(good)
    # Iterating again retries the batch that failed and finishes the epoch; the next is whole.
    assert [(b["epoch"], b["index"]) for b in loader] == [(0, 1), (0, 2), (0, 3)]
    assert [(b["epoch"], b["index"]) for b in loader] == [(1, i) for i in range(4)]
