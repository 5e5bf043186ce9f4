"""Presets, the training loop, exact resume, checkpoints, the reference importer and DDP."""

from __future__ import annotations

import csv
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from compass import checkpoint as ckpt
from compass.config import PRESET_CONFIGS
from compass.methods import METHODS, method_config
from compass.models.graph import MultimodalGraph
from compass.pretrain import main

TINY = ["--size", "32x32", "--width", "0.125", "--batch-size", "2", "--blocks", "3", "--threads", "1", "--quiet", "--probe-every", "0"]


def batch(b: int = 3, n: int = 3, size: int = 32) -> dict[str, torch.Tensor]:
    return {
        "rgb": torch.randint(0, 255, (b, n, 3, 1, size, size), dtype=torch.uint8),
        "depth": torch.rand(b, n, 1, 1, size, size) * 10,
        "flow": torch.randn(b, n, 2, 1, size, size),
        "same_moment": torch.eye(b, dtype=torch.bool),
    }


@pytest.mark.parametrize("preset", sorted(METHODS))
def test_every_preset_builds_and_takes_a_step(preset: str) -> None:
    torch.manual_seed(0)
    model = MultimodalGraph(method_config(preset, width=0.125))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    out = model(batch())
    assert torch.isfinite(out["loss"])
    if preset == "scratch":
        assert set(out) == {"loss"}
        return
    before = [p.detach().clone() for p in model.parameters()]
    out["loss"].backward()
    opt.step()
    assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters()))
    assert any(k.startswith("acc_") for k in out)


def losses(out: Path) -> dict[int, float]:
    return {int(r["step"]): float(r["loss"]) for r in csv.DictReader((out / "metrics.csv").open())}


def test_a_resumed_run_reproduces_the_uninterrupted_one(tartanair: Path, tmp_path: Path) -> None:
    common = ["--data", str(tartanair), *TINY, "--save-every", "2"]
    assert main(["--out", str(tmp_path / "full"), "--max-steps", "4", *common]) == 0
    assert main(["--out", str(tmp_path / "cut"), "--max-steps", "2", *common]) == 0
    assert main(["--out", str(tmp_path / "cut"), "--max-steps", "4", "--resume", "auto", *common]) == 0
    full, cut = losses(tmp_path / "full"), losses(tmp_path / "cut")
    assert sorted(cut) == [1, 2, 3, 4]
    for step in (3, 4):
        assert cut[step] == full[step], (step, cut[step], full[step])
    # Artefacts: config, checkpoints with sidecars, the loss plot.
    folder = tmp_path / "full" / "checkpoints"
    assert ckpt.latest_step(folder) == 4
    assert (tmp_path / "full/config.json").is_file() and (tmp_path / "full/loss_curves.png").is_file()
    assert '"keys"' in (folder / "step_0000004.json").read_text()


def test_safetensors_round_trip(tmp_path: Path) -> None:
    model = MultimodalGraph(method_config("compass", width=0.125))
    path = ckpt.save_checkpoint(tmp_path, 7, model, {"preset": "compass"}, {"step": 7, "torch_rng": torch.get_rng_state()})
    again = MultimodalGraph(method_config("compass", width=0.125))
    again.load_state_dict(ckpt.load_weights(path))
    for (k, a), b in zip(model.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k
    state = ckpt.load_state(tmp_path, 7)
    assert state["step"] == 7 and not list(tmp_path.glob("*.tmp"))


def test_two_gloo_processes_end_with_the_same_weights(tartanair: Path, tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
         "-m", "compass.pretrain", "--data", str(tartanair), "--out", str(tmp_path / "ddp"), "--max-steps", "2",
         "--device", "cpu", *TINY],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    digests = dict(re.findall(r"rank (\d) weights digest (\w+)", result.stdout))
    assert set(digests) == {"0", "1"} and digests["0"] == digests["1"]
    rows = list(csv.DictReader((tmp_path / "ddp/metrics.csv").open()))
    assert [r["step"] for r in rows] == ["1", "2"]  # rank 0 alone writes


def test_modalities_and_weights_from_the_command_line(tartanair: Path, tmp_path: Path) -> None:
    out = tmp_path / "seg"
    args = ["--data", str(tartanair), "--out", str(out), "--max-steps", "1", "--spatial", "rgb,depth,seg",
            "--loss-weights", "s=0.5", *TINY]
    assert main(args) == 0
    import json

    sidecar = json.loads((out / "checkpoints/step_0000001.json").read_text())
    assert sidecar["modalities"] == ["rgb", "depth", "seg", "flow"]
    assert any(k.startswith("encoders.seg.") for k in sidecar["keys"])
    assert sidecar["config"]["loss_weights"] == {"s": 0.5}


def test_graph_options_are_recorded_and_a_resume_into_another_graph_is_refused(
        tartanair: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from compass.weights import load_graph

    out = tmp_path / "legacy"
    common = ["--data", str(tartanair), "--out", str(out), *TINY]
    assert main([*common, "--max-steps", "1", "--graph-variant", "legacy", "--spatial-loss", "instance"]) == 0
    recorded = json.loads((out / "config.json").read_text())
    assert recorded["graph_variant"] == "legacy" and recorded["graph_options"] == {"spatial_loss": "instance"}
    graph = recorded["graph"]
    assert (graph["aggregate"], graph["st_anchors"], graph["spatial_loss"], graph["reduction"]) == (
        "after_projection", "anchor", "instance", "mean")
    weights = out / "checkpoints" / "step_0000001.safetensors"
    rebuilt = load_graph(weights)
    assert rebuilt.config.aggregate == "after_projection" and rebuilt.config.spatial_loss == "instance"
    before = (out / "config.json").read_text()
    assert main([*common, "--max-steps", "2"]) == 2  # the paper's graph cannot resume these weights
    err = capsys.readouterr().err
    assert "aggregate" in err and "step_0000001.json" in err and "--graph-variant legacy" in err
    assert (out / "config.json").read_text() == before
    # Other data settings: refused too, naming them (the weights would fit, the run would not).
    assert main([*common, "--max-steps", "2", "--graph-variant", "legacy", "--spatial-loss", "instance",
                 "--size", "48x32"]) == 2
    err = capsys.readouterr().err
    assert "data.loader.size: [32, 32] there, [32, 48] here" in err and "--resume none" in err
    assert (out / "config.json").read_text() == before
    # Where and how fast it reads may change.
    assert main([*common, "--max-steps", "2", "--graph-variant", "legacy", "--spatial-loss", "instance",
                 "--threads", "2"]) == 0


def test_a_checkpoint_of_the_first_release_rebuilds_its_graph(tmp_path: Path) -> None:
    from compass.methods import legacy_config
    from compass.weights import load_graph

    torch.manual_seed(0)
    old = MultimodalGraph(legacy_config("cmc", width=0.125))
    # compass 0.1.0 wrote the run's settings, not the graph.
    sidecar = {"config": {"preset": "cmc", "width": 0.125, "spatial": None, "temporal": None, "loss_weights": None},
               "preset": "cmc", "modalities": ["rgb", "depth", "flow"]}
    path = ckpt.save_checkpoint(tmp_path, 3, old, sidecar, {"step": 3})
    again = load_graph(path)
    assert again.config == old.config and not again.config.symmetric
    for (k, a), b in zip(old.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(FileNotFoundError, match="sidecar"):
        path.with_suffix(".json").unlink()
        load_graph(path)


def test_bf16_autocast_and_compile_on_the_cpu(tartanair: Path, tmp_path: Path) -> None:
    # aot_eager: dynamo and AOT autograd trace the graph as inductor would, without the minutes of
    # C++ code generation a CPU's first inductor step takes (benches/JOURNAL-2026-12.md).
    out = tmp_path / "fast"
    args = ["--data", str(tartanair), "--out", str(out), "--max-steps", "2", "--device", "cpu", "--precision", "bf16", "--compile",
            "--compile-backend", "aot_eager", *TINY]
    assert main(args) == 0
    got = losses(out)
    assert sorted(got) == [1, 2] and all(math.isfinite(v) for v in got.values())
    import json

    recorded = json.loads((out / "config.json").read_text())
    assert recorded["precision"] == "bf16" and recorded["compile"] and recorded["compile_backend"] == "aot_eager"


def test_help_explains_every_flag(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    for flag in ("--preset", "--scale", "--config", "--init", "--keep-last", "--data", "--out", "--max-steps", "--epochs", "--device",
                 "--compile", "--resume",
                 "--graph-variant", "--aggregate", "--st-anchors", "--spatial-loss", "--reduction"):
        assert flag in text


def test_config_json_round_trips(tmp_path: Path) -> None:
    import json

    from compass.config import PRESET_CONFIGS, PretrainConfig

    for cfg in PRESET_CONFIGS.values():
        cfg.save(tmp_path / "config.json")
        assert PretrainConfig.from_dict(json.loads((tmp_path / "config.json").read_text())) == cfg


def test_data_without_flow_trains_on_flow_derived_from_depth_and_poses(tartanair_copy: Path, tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Images, depth and poses but no flow (as many TartanAir downloads): the default preset
    trains on flow derived from depth and poses; without depth (or with --flow-source files)
    one line names the missing stream and the remedies, exit 2, and no run folder is left."""
    import json
    import shutil

    for flow in tartanair_copy.glob("*/*/*/flow"):
        shutil.rmtree(flow)
    out = tmp_path / "run"
    assert main(["--data", str(tartanair_copy), "--out", str(out), "--max-steps", "1", *TINY]) == 0
    assert json.loads((out / "config.json").read_text())["graph"]["losses"] == ["m", "s", "sm"]
    refused = tmp_path / "refused"
    assert main(["--data", str(tartanair_copy), "--out", str(refused), "--max-steps", "1", "--flow-source", "files",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "flow missing" in err[0] and "--flow-source auto" in err[0], err
    for depth in tartanair_copy.glob("*/*/*/depth_left"):
        shutil.rmtree(depth)
    assert main(["--data", str(tartanair_copy), "--out", str(refused), "--max-steps", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "compass.data.flow" in err[0] and "--spatial" in err[0], err
    assert not refused.exists()
    # A preset whose streams the data has trains on it.
    assert main(["--data", str(tartanair_copy), "--out", str(refused), "--preset", "rgb", "--max-steps", "1", *TINY]) == 0


@pytest.mark.parametrize("flags, reason", [
    (["--objectives", ""], "trains nothing"),
    (["--loss-weights", "m=0,s=0,sm=0"], "cannot depend on the weights"),
    (["--spatial", "rgb", "--temporal", ""], "needs a temporal modality"),
    (["--objectives", "s", "--spatial", "rgb"], "needs two spatial modalities"),
])
def test_runs_that_would_train_nothing_are_refused_at_the_start(flags: list[str], reason: str, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["--out", str(out), "--max-steps", "1", "--quiet", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and reason in err[0], err
    assert not out.exists()


def test_config_json_lists_the_objectives_trained(tartanair: Path, tmp_path: Path) -> None:
    import json

    out = tmp_path / "run"
    assert main(["--data", str(tartanair), "--out", str(out), "--max-steps", "1", "--loss-weights", "sm=0",
                 "--objectives", "m,s,sm", *TINY]) == 0
    recorded = json.loads((out / "config.json").read_text())
    assert recorded["graph"]["losses"] == ["m", "s"] and recorded["objectives"] == ["m", "s", "sm"]
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert "loss_sm" not in rows[0] and "loss_m" in rows[0]


def test_the_old_cpu_bf16_switch_names_precision_bf16(capsys: pytest.CaptureFixture[str]) -> None:
    from compass.config import PretrainConfig
    from compass.pretrain import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["--amp-cpu"])
    assert "--amp-cpu was renamed: use --precision bf16" in capsys.readouterr().err
    # A config.json written before --precision existed reads as it ran.
    assert PretrainConfig.from_dict({"amp_cpu": True}).precision == "bf16"
    assert PretrainConfig.from_dict({"amp_cpu": True, "amp": False}).precision == "auto"
    assert PretrainConfig.from_dict({"amp_cpu": False}).precision == "auto"


def test_max_steps_is_the_total_the_run_trains(tartanair: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--max-steps N trains N steps even where the preset's epochs hold fewer (Lightning's and
    timm's meaning), and a finished run's remedy names a flag that can help."""
    one = tmp_path / "one-epoch"
    assert main(["--data", str(tartanair), "--out", str(one), *TINY, "--epochs", "1"]) == 0
    per_epoch = max(losses(one))
    steps = PRESET_CONFIGS["cpu"].optim.epochs * per_epoch + 2  # past the preset's own epochs
    out = tmp_path / "total"
    assert main(["--data", str(tartanair), "--out", str(out), *TINY, "--max-steps", str(steps)]) == 0
    assert max(losses(out)) == steps
    capsys.readouterr()
    assert main(["--data", str(tartanair), "--out", str(out), *[a for a in TINY if a != "--quiet"],
                 "--max-steps", str(steps)]) == 0
    said = capsys.readouterr().out
    assert "nothing to train" in said and "--max-steps" in said and "--epochs" not in said


def test_a_cache_prepared_with_the_defaults_serves_a_default_run(tartanair: Path, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """``compass.data.prepare ROOT --out DIR --size S`` prepares what a default run at size S
    reads (the pretraining loader's crops and scales, not the bare loader's), and the run says
    so at its end: every frame found, none written beside them."""
    from compass.data.prepare import folder_bytes, main as prepare_main

    cache = tmp_path / "prepared"
    assert prepare_main([str(tartanair), "--out", str(cache), "--size", "32x32", "--quiet"]) == 0
    size = folder_bytes(str(cache))
    capsys.readouterr()
    assert main(["--data", str(tartanair), "--out", str(tmp_path / "run"), *[a for a in TINY if a != "--quiet"],
                 "--max-steps", "2", "--prepared-dir", str(cache)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("prepared cache"))
    assert " 0 missed" in line and " 0 written" in line and "frames found" in line, line
    assert folder_bytes(str(cache)) == size  # nothing doubled


def test_start_step_gives_small_data_more_clips_an_epoch(tartanair: Path, tmp_path: Path) -> None:
    tiled, every = tmp_path / "tiled", tmp_path / "every"
    assert main(["--data", str(tartanair), "--out", str(tiled), *TINY, "--epochs", "1"]) == 0
    assert main(["--data", str(tartanair), "--out", str(every), *TINY, "--epochs", "1", "--start-step", "1"]) == 0
    assert max(losses(every)) > 2 * max(losses(tiled))
