"""The precision policy: bfloat16 only where it was asked for or the CPU computes it natively,
``--precision fp32`` always honoured, and the bf16 step against the float32 reference; the step
benchmark's smoke run."""

from __future__ import annotations

import statistics
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from compass import training
from compass.methods import method_config
from compass.models.graph import MultimodalGraph
from compass.pretrain import main
from compass.training import Precision

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("native", [False, True])
def test_bf16_is_chosen_only_where_the_cpu_computes_it(native: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(training, "cpu_has_native_bf16", lambda: native)
    assert Precision.choose("cpu").bf16 is native
    assert Precision.choose("cpu", precision="fp32").bf16 is False
    assert Precision.choose("cpu", amp=False).bf16 is False  # --no-amp turns the automatic choice off
    assert Precision.choose("cpu", precision="bf16").bf16 is True
    with pytest.raises(ValueError, match="precision must be one of"):
        Precision.choose("cpu", precision="fp16")


def test_precision_fp32_is_honoured_on_a_bf16_cpu(tartanair: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    import json

    monkeypatch.setattr(training, "cpu_has_native_bf16", lambda: True)
    tiny = ["--size", "32x32", "--width", "0.125", "--batch-size", "2", "--blocks", "3", "--threads", "1", "--quiet",
            "--probe-every", "0", "--max-steps", "1"]
    assert main(["--data", str(tartanair), "--out", str(tmp_path / "a"), "--precision", "fp32", *tiny]) == 0
    assert ", fp32)" in capsys.readouterr().out
    assert json.loads((tmp_path / "a/config.json").read_text())["precision"] == "fp32"
    assert main(["--data", str(tartanair), "--out", str(tmp_path / "b"), *tiny]) == 0
    assert ", bf16)" in capsys.readouterr().out


def test_the_bf16_step_follows_the_fp32_reference_on_one_batch() -> None:
    """bfloat16 keeps 8 bits of mantissa. On one batch of the tiny model, for three
    initialisations: the loss within 2 % of float32's, the whole gradient within a cosine of 0.8
    of it and the median convolution's weight gradient within 0.85. Measured over seeds 0-5 on
    an AVX2 CPU (bfloat16 emulated): the loss within 0.18-0.82 %, the whole gradient 0.848-0.925,
    the median convolution 0.909-0.932. A single layer's cosine is no test: its worst over those
    seeds is 0.67-0.89, as which of several equal bfloat16 values max-pooling sends the gradient
    to moves it; batch-norm scales and shifts, whose gradients are sums over every pixel, agree
    less still."""
    g = torch.Generator().manual_seed(0)
    data = {"rgb": torch.randint(0, 255, (3, 3, 3, 1, 32, 32), dtype=torch.uint8, generator=g),
            "depth": torch.rand(3, 3, 1, 1, 32, 32, generator=g) * 10, "flow": torch.randn(3, 3, 2, 1, 32, 32, generator=g),
            "same_moment": torch.eye(3, dtype=torch.bool)}

    def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
        return float(torch.nn.functional.cosine_similarity(a, b, dim=0))

    for seed in range(3):
        results = []
        for bf16 in (False, True):
            torch.manual_seed(seed)
            model = MultimodalGraph(method_config("compass", width=0.125)).train()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                loss = model(data)["loss"]
            loss.float().backward()
            results.append((float(loss.detach()), {n: p.grad.flatten().float() for n, p in model.named_parameters()
                                                    if p.grad is not None}))
        (l32, g32), (l16, g16) = results
        assert abs(l16 - l32) <= 0.02 * abs(l32), seed
        assert cosine(torch.cat(list(g32.values())), torch.cat([g16[n] for n in g32])) >= 0.8, seed
        convs = [cosine(g32[n], g16[n]) for n in g32
                 if n.endswith(".weight") and "conv" in n.split(".")[-2] and g32[n].norm() > 0]
        assert len(convs) > 10 and statistics.median(convs) >= 0.85, (seed, sorted(convs))


def test_the_step_benchmark_runs() -> None:
    done = subprocess.run([sys.executable, str(REPO / "benches/step_speed.py"), "--smoke", "--threads", "1", "--compile"],
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    for name in ("pretrain", "racing", "vo"):
        assert f"  {name}" in done.stdout and "GFLOP/s" in done.stdout
    assert "matmul" in done.stdout
    # The convolutions' floor and the compiled step, once per step.
    assert done.stdout.count("convolutions alone") == 3 and done.stdout.count("torch.compile: first step") == 3


def test_the_channels_last_encoder_computes_what_the_contiguous_one_does() -> None:
    """Against a float64 reference, a float32 encoder's gradients in either layout are off by
    float32 rounding alone: here at most 0.075 % (contiguous) and 0.47 % (channels-last) of each
    tensor's largest gradient, held to 1 % and ten times the contiguous error. (At the default
    run's size, width 0.25 at 64x64, 5e-6 and 2e-5. The whole graph's gradients differ by a few
    per cent between layouts; so they do when the depth input is scaled by 1 + 1e-6: the
    contrastive loss amplifies rounding there, not the layout.)"""
    from compass.models.encoders import create_encoder
    from compass.training import fast_layout

    torch.manual_seed(0)
    x = torch.randn(2, 1, 4, 32, 32, dtype=torch.float64)
    state = create_encoder("resnet18_2d3d", "depth", width=0.125).state_dict()
    weights = torch.randn(2, 64, 1, 4, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)

    def gradients(dtype: torch.dtype, channels_last: bool) -> dict[str, torch.Tensor]:
        enc = create_encoder("resnet18_2d3d", "depth", width=0.125).train()
        enc.load_state_dict(state)
        enc = enc.to(dtype)
        if channels_last:
            fast_layout(enc, torch.device("cpu"))
            assert enc.conv1.weight.is_contiguous(memory_format=torch.channels_last_3d)
        out = enc(x.to(dtype))
        (out * weights[: out.shape[0], : out.shape[1], : out.shape[2], : out.shape[3], : out.shape[4]].to(dtype)).sum().backward()
        return {n: p.grad.double() for n, p in enc.named_parameters()}

    reference = gradients(torch.float64, False)
    errors = []
    for channels_last in (False, True):
        grads = gradients(torch.float32, channels_last)
        errors.append(max(float((grads[n] - reference[n]).abs().max() / (reference[n].abs().max() + 1e-30)) for n in grads))
    assert max(errors) < 1e-2 and errors[1] <= 10 * errors[0] + 1e-5, errors


def test_the_layout_setting_chooses_the_convolutions_memory_format() -> None:
    """``auto`` is channels-last on the CPU only; ``channels-last`` on any device (what the GPU
    script times on CUDA); ``contiguous`` never; anything else is refused."""
    from compass.models.encoders import create_encoder
    from compass.training import fast_layout

    def first_conv(device: str, layout: str) -> torch.Tensor:
        enc = create_encoder("resnet18_2d3d", "rgb", width=0.125)
        # The device is only read, never moved to: a "cuda" model is checked on the CPU.
        return fast_layout(enc, torch.device(device), layout).conv1.weight

    channels_last = torch.channels_last_3d
    assert first_conv("cpu", "auto").is_contiguous(memory_format=channels_last)
    assert not first_conv("cpu", "auto").is_contiguous()
    assert first_conv("cuda", "auto").is_contiguous()
    assert first_conv("cuda", "channels-last").is_contiguous(memory_format=channels_last)
    assert first_conv("cpu", "contiguous").is_contiguous()
    with pytest.raises(ValueError, match="layout must be one of"):
        first_conv("cpu", "nhwc")
