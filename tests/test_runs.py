"""The run folder shared by pretraining, fine-tuning and VO: settings checks, resume modes,
metrics that survive a torn row, checkpoints named by what they count."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from compass import checkpoint as ckpt
from compass.runs import RunFolder, differing_settings, flatten_settings, parse_resume


def test_settings_differences_are_named_and_runtime_ones_left_out() -> None:
    held = {"width": 0.25, "data": {"loader": {"size": [64, 64], "num_threads": 2}}, "optim": {"epochs": 4}}
    ours = {"width": 0.5, "data": {"loader": {"size": (64, 64), "num_threads": 0}}, "optim": {"epochs": 9}, "new": 1}
    assert flatten_settings(ours)["data.loader.size"] == [64, 64]
    assert differing_settings(held, ours, ("data.loader.num_threads", "optim")) == [
        "new: 'absent' there, 1 here", "width: 0.25 there, 0.5 here"]


def test_what_a_resume_may_change_is_marked_beside_each_setting_and_shared_settings_are_one_class() -> None:
    from dataclasses import fields

    from compass.config import PretrainConfig
    from compass.finetune.task import RegressionConfig
    from compass.finetune.vo import VOConfig
    from compass.utils.settings import FinetuneSettings, RunSettings, runtime_settings

    loader = ("num_threads", "prefetch", "cache_bytes", "cache_dir", "prepared_dir", "prepared_bytes", "on_error", "rank",
              "world_size", "modalities")
    assert set(runtime_settings(PretrainConfig())) == {
        "device", "amp", "keep_last", "precision", "compile", "compile_backend", "layout", "save_every", "probe_every",
        "optim.epochs", "optim.max_steps", *(f"data.loader.{k}" for k in loader)}
    assert set(runtime_settings(RegressionConfig)) == {"device", "amp", "keep_last", "threads", "epochs"}
    assert set(runtime_settings(VOConfig)) == {"device", "amp", "keep_last", "threads", "steps", "save_every"}
    shared = {f.name for f in fields(RunSettings)}
    assert shared == {"seed", "device", "amp", "keep_last"}
    for config in (PretrainConfig, RegressionConfig, VOConfig):
        assert issubclass(config, RunSettings)
    assert issubclass(RegressionConfig, FinetuneSettings) and issubclass(VOConfig, FinetuneSettings)


@pytest.mark.parametrize(("value", "mode"), [(True, "auto"), (False, "none"), ("auto", "auto"), (" None", "none"),
                                             ("12", 12), (3, 3)])
def test_resume_modes(value: object, mode: object) -> None:
    assert parse_resume(value) == mode  # type: ignore[arg-type]


def test_a_bad_resume_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="auto, none or a checkpoint number"):
        parse_resume("latest")


def _run(tmp_path: Path, **settings: object) -> tuple[RunFolder, torch.nn.Module, torch.optim.Optimizer]:
    model = torch.nn.Linear(2, 1)
    run = RunFolder(tmp_path, "epoch", {"lr": 0.1, "epochs": 2, **settings}, runtime=("epochs",), log=lambda _: None)
    return run, model, torch.optim.SGD(model.parameters(), lr=0.1)


def test_resume_only_into_the_same_settings_and_none_starts_afresh(tmp_path: Path) -> None:
    run, model, opt = _run(tmp_path)
    assert run.resume("auto", model, opt) is None
    run.begin(0, fresh=False)
    for epoch in (1, 2):
        run.log_metrics({"epoch": epoch, "loss": 1.0 / epoch})
        run.save(epoch, model, {}, {"optimizer": opt.state_dict(), "step": epoch, "torch_rng": torch.get_rng_state()})
    assert (tmp_path / "checkpoints/epoch_0000002.safetensors").is_file()
    # More epochs: the same run, continued.
    run, model, opt = _run(tmp_path, epochs=5)
    assert run.resume("auto", model, opt)["step"] == 2  # type: ignore[index]
    # Another learning rate: refused, naming it; nothing written.
    config = (tmp_path / "config.json").read_text()
    other, model, opt = _run(tmp_path, lr=0.5)
    with pytest.raises(ValueError, match=r"lr: 0.1 there, 0.5 here.*--resume none"):
        other.resume("auto", model, opt)
    assert (tmp_path / "config.json").read_text() == config
    # --resume none: the old run's checkpoints go, its metrics too.
    assert other.resume("none", model, opt) is None
    other.begin(0, fresh=True)
    assert ckpt.checkpoint_steps(tmp_path / "checkpoints", "epoch") == [] and other.metrics() == []


def test_a_row_cut_short_by_a_crash_is_dropped_on_resume(tmp_path: Path) -> None:
    run, _, _ = _run(tmp_path)
    run.begin(0, fresh=False)
    run.log_metrics({"epoch": 1, "loss": 0.5, "acc": 0.1})
    with run.metrics_path.open("a") as f:
        f.write("2,0.4")  # the process died mid-line
    run.begin(2, fresh=False)
    assert run.metrics() == [{"epoch": 1.0, "loss": 0.5, "acc": 0.1}]


def test_a_missing_repeat_folder_points_at_the_run_folder(tmp_path: Path) -> None:
    from compass.checkpoint import resolve_checkpoint

    (tmp_path / "racing").mkdir()
    (tmp_path / "racing" / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match=f"{tmp_path / 'racing'} is a run folder: pass it"):
        resolve_checkpoint(tmp_path / "racing" / "run0")
    with pytest.raises(FileNotFoundError, match="no such checkpoint file or run folder$"):
        resolve_checkpoint(tmp_path / "elsewhere" / "run0")
