"""What a careless or hostile user can do to a run folder and a writer, one test per case: each
ends in a clear error or a sound fallback, never a traceback or a silently wrong file."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from compass.pretrain import main
from compass.utils.files import atomic_write, read_csv_numbers

TINY = ["--size", "32x32", "--width", "0.125", "--batch-size", "2", "--blocks", "3", "--threads", "1", "--quiet",
        "--probe-every", "0", "--save-every", "1"]


def test_a_garbled_config_in_the_newest_sidecar_falls_back_to_the_one_before(tartanair: Path, tmp_path: Path,
                                                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "2", *TINY]) == 0
    sidecar = out / "checkpoints" / "step_0000002.json"
    meta = json.loads(sidecar.read_text())
    meta["config"] = "garbage"
    sidecar.write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "3", *TINY]) == 0
    said = capsys.readouterr()
    assert "Traceback" not in said.err
    steps = [int(r["step"]) for r in read_csv_numbers(out / "metrics.csv")]
    assert steps == [1, 2, 3]  # step 2 trained again from step 1's checkpoint


def test_a_second_header_row_in_metrics_does_not_block_a_resume(tartanair: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "2", *TINY]) == 0
    metrics = out / "metrics.csv"
    lines = metrics.read_text().splitlines(keepends=True)
    metrics.write_text("".join([*lines, lines[0]]))  # the header again, as a restarted writer leaves it
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "3", *TINY]) == 0
    assert [int(r["step"]) for r in read_csv_numbers(metrics)] == [1, 2, 3]


def test_two_writers_of_one_file_never_share_a_temporary_name(tmp_path: Path) -> None:
    """Each writer renames a whole file of its own: the result is one of the two, never a mix or
    a truncated file, and no temporary file is left."""
    target = tmp_path / "flow.npy"
    names: list[str] = []
    barrier = threading.Barrier(2)

    def write(payload: bytes) -> None:
        def body(tmp: Path) -> None:
            names.append(tmp.name)
            barrier.wait(timeout=10)  # both temporaries exist at once
            tmp.write_bytes(payload)

        atomic_write(target, body)

    threads = [threading.Thread(target=write, args=(bytes([k]) * 100_000,)) for k in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(names)) == 2 and target.read_bytes() in (b"\x01" * 100_000, b"\x02" * 100_000)
    assert not list(tmp_path.glob("*.tmp"))


def test_prepare_says_so_when_the_folder_cannot_keep_the_frames(tartanair: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    from compass.data.prepare import main as prepare_main

    code = prepare_main([str(tartanair), "--out", str(tmp_path / "p"), "--size", "32x32", "--quiet", "--max-gb", "1e-6"])
    err = capsys.readouterr().err
    assert code == 1 and "could not be kept" in err, err


def test_out_naming_a_file_is_one_line_not_file_exists(tartanair: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "notes.txt"
    target.write_text("mine")
    assert main(["--data", str(tartanair), "--out", str(target), "--max-steps", "1", *TINY]) == 2
    err = capsys.readouterr().err
    assert "is a file; --out names a run folder" in err and "File exists" not in err, err
    assert target.read_text() == "mine"


@pytest.mark.parametrize("command", ["verify", "prepare"])
def test_ctrl_c_on_verify_or_prepare_is_one_line_and_exit_130(command: str, tartanair: Path, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    from compass.data import prepare, verify

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    module = verify if command == "verify" else prepare
    monkeypatch.setattr(module, command, interrupted)
    argv = [str(tartanair)] + (["--out", str(tmp_path / "prepared")] if command == "prepare" else [])
    assert module.main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted" in err[0] and "Traceback" not in err[0]


def test_verify_on_an_unreadable_folder_is_one_line_naming_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    from compass.data import verify

    def refused(*args: object, **kwargs: object) -> None:
        raise PermissionError(13, "Permission denied", str(tmp_path / "lost+found"))

    monkeypatch.setattr(verify, "verify", refused)
    assert verify.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lost+found" in err[0] and "Permission denied" in err[0]
