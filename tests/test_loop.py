"""The one training loop (compass.loop) on a toy run: counting, rows, checkpoints at their
counts, best.json and retention from the validation metric, a signal's stop and the resume
after it, and a pass that trains nothing; then the fine-tuning loop stopped between two
validations and resumed, against the same run uninterrupted."""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn

from compass import checkpoint as ckpt
from compass.finetune import task as task_module
from compass.finetune.task import RegressionConfig
from compass.finetune.task import run as finetune
from compass.loop import Loop
from compass.runs import RunFolder
from compass.synth.racing import RacingSpec, write_racing
from compass.training import Stopped, checkpoint_state, make_optimizer


class ToyRun(Loop):
    """Three items a pass; a checkpoint every second count; the validation score is |count - 3|."""

    def __init__(self, folder: RunFolder, count: int = 0, total: int = 7, signal_at: int | None = None,
                 skip_all: bool = False) -> None:
        torch.manual_seed(0)
        model = nn.Linear(2, 1)
        super().__init__(folder, model, count, total, "val", folder.metrics())
        self.optimizer = make_optimizer(model, 1e-2)
        self.signal_at, self.skip_all, self.passes = signal_at, skip_all, 0

    def items(self) -> list[int]:
        self.passes += 1
        return [0, 1, 2]

    def train(self, item: int) -> dict[str, Any] | None:
        if self.skip_all:
            return None
        if self.signal_at == self.count + 1:
            signal.raise_signal(signal.SIGTERM)  # GracefulStop turns it into a flag
        return {"loss": float(item)}

    def checkpoint_due(self) -> bool:
        return self.count % 2 == 0

    def score(self, row: dict[str, Any], due: bool) -> dict[str, Any]:
        return {**row, "val": abs(self.count - 3) if due else ""}

    def state(self) -> dict[str, Any]:
        return checkpoint_state(self.count, self.optimizer)


def folder(out: Path, keep_last: int = 1) -> RunFolder:
    f = RunFolder(out, "step", {"lr": 0.01}, keep_last=keep_last, log=lambda _: None)
    f.begin(0, fresh=False)
    return f


def test_the_loop_counts_logs_checkpoints_and_keeps_the_best(tmp_path: Path) -> None:
    run = ToyRun(folder(tmp_path))
    run.run()
    assert run.count == 7 and run.passes == 3  # the third pass stops at the total
    assert [int(r["step"]) for r in run.folder.metrics()] == list(range(1, 8))
    # Checkpoints at 2, 4, 6 and the last (7); the best by |count - 3| is 2 or 4 (both 1): the first.
    best = json.loads((tmp_path / "best.json").read_text())
    assert best == {"step": 2, "metric": "val", "value": 1.0, "weights": "checkpoints/step_0000002.safetensors"}
    kept = sorted(p.name for p in (tmp_path / "checkpoints").glob("*.safetensors"))
    assert kept == ["step_0000002.safetensors", "step_0000007.safetensors"]  # keep_last 1 and the best


def test_a_signal_checkpoints_that_count_and_the_run_continues_from_it(tmp_path: Path) -> None:
    run = ToyRun(folder(tmp_path, keep_last=0), signal_at=3)
    with pytest.raises(Stopped, match=r"SIGTERM: stopped after step 3 of 7, checkpoint .*step_0000003.*run the same command again"):
        run.run()
    run.folder.close()  # the stopped process's exit
    assert ckpt.weights_path(tmp_path / "checkpoints", 3, "step").is_file()  # not due at 3: written for the stop
    f = RunFolder(tmp_path, "step", {"lr": 0.01}, log=lambda _: None)
    f.begin(3, fresh=False)
    again = ToyRun(f, count=3)
    again.run()
    assert [int(r["step"]) for r in f.metrics()] == list(range(1, 8))


def test_a_pass_that_trains_nothing_is_an_error_not_a_hang(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="an epoch gave nothing to train on"):
        ToyRun(folder(tmp_path), skip_all=True).run()


def _weights(out: Path, epoch: int) -> dict[str, torch.Tensor]:
    return ckpt.load_weights(ckpt.weights_path(out / "checkpoints", epoch, "epoch"))


def test_fine_tuning_stopped_between_validations_resumes_to_the_same_run(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    data = write_racing(tmp_path / "racing", RacingSpec(tracks=3, runs=1, frames=20, size=(32, 32)), progress=False)
    cfg = RegressionConfig("racing", str(data), "seen", size=(32, 32), width=0.125, batch_size=8, epochs=4, val_every=2,
                           threads=1, keep_last=0)
    quiet = {"log": lambda _: None}
    whole = finetune(cfg, tmp_path / "whole", **quiet)

    one_epoch = task_module.train_one_epoch

    def then_sigterm(*args: Any, **kwargs: Any) -> float:
        loss = one_epoch(*args, **kwargs)
        if args[6] == 1:  # the first epoch: a signal before the first validation
            signal.raise_signal(signal.SIGTERM)
        return loss

    monkeypatch.setattr(task_module, "train_one_epoch", then_sigterm)
    with pytest.raises(Stopped, match="stopped after epoch 1 of 4"):
        finetune(cfg, tmp_path / "split", **quiet)
    monkeypatch.setattr(task_module, "train_one_epoch", one_epoch)
    resumed = finetune(cfg, tmp_path / "split", **quiet)
    assert resumed == whole  # the same scores, train loss of the epochs across the stop included
    for epoch in (2, 4):
        a, b = _weights(tmp_path / "whole", epoch), _weights(tmp_path / "split", epoch)
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "whole" / "metrics.csv").read_text() == (tmp_path / "split" / "metrics.csv").read_text()
