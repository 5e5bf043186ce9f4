"""The helpers every training loop shares (compass.training), tested once here, and a check
that the three loops (pretraining, fine-tuning, visual odometry) use them and the one loop
(compass.loop) rather than their own."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch
from torch import nn

from compass.training import Precision, checkpoint_state, freeze, make_optimizer, optimiser_step, train_mode

PACKAGE = Path(__file__).resolve().parents[1] / "python" / "compass"
LOOPS = ("pretrain.py", "finetune/task.py", "finetune/vo.py")


def _net() -> nn.Sequential:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8), nn.ReLU(), nn.Linear(8, 1))


def test_bfloat16_only_where_asked_and_never_from_fp32_flags() -> None:
    assert Precision.choose("cpu").bf16 is False  # CUDA-only by default
    assert Precision.choose("cpu", amp=True, amp_cpu=True).bf16 is True
    assert Precision.choose("cpu", amp=False, amp_cpu=True).bf16 is False
    x = torch.randn(3, 4)
    with Precision.choose("cpu", amp_cpu=True).autocast():
        assert (x @ x.T).dtype == torch.bfloat16
    with Precision.choose("cpu").autocast():
        assert (x @ x.T).dtype == torch.float32


def test_one_step_is_zero_grad_backward_step() -> None:
    x, y = torch.randn(16, 4), torch.randn(16, 1)
    ours, reference = _net(), _net()
    opt_ours = make_optimizer(ours, 1e-2)
    opt_ref = torch.optim.Adam(reference.parameters(), lr=1e-2, fused=True)
    for _ in range(3):
        loss = optimiser_step(opt_ours, Precision.choose("cpu"), lambda: nn.functional.mse_loss(ours(x), y))
        assert not loss.requires_grad
        opt_ref.zero_grad()
        ref_loss = nn.functional.mse_loss(reference(x), y)
        ref_loss.backward()  # type: ignore[no-untyped-call]
        opt_ref.step()
        assert torch.equal(loss, ref_loss.detach())
    for a, b in zip(ours.parameters(), reference.parameters()):
        assert torch.equal(a, b)


def test_a_scaler_scales_the_backward_pass() -> None:
    net, x = _net(), torch.randn(8, 4)
    opt = make_optimizer(net, 1e-2)
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**10)
    before = [p.detach().clone() for p in net.parameters()]
    optimiser_step(opt, Precision.choose("cpu"), lambda: net(x).pow(2).mean(), scaler)
    assert any(not torch.equal(a, p) for a, p in zip(before, net.parameters()))


def test_a_frozen_encoder_keeps_its_weights_and_its_batch_norm_statistics() -> None:
    net = _net()
    encoder = net[:2]
    freeze(encoder)
    opt = make_optimizer(net, 1e-1)
    assert {id(p) for p in opt.param_groups[0]["params"]} == {id(p) for p in net[3].parameters()}
    weights = [p.detach().clone() for p in encoder.parameters()]
    stats = net[1].running_mean.clone()
    train_mode(net, frozen=encoder)
    assert net.training and not net[1].training and net[3].training
    optimiser_step(opt, Precision.choose("cpu"), lambda: net(torch.randn(16, 4) * 5 + 3).mean())
    assert all(torch.equal(a, b) for a, b in zip(weights, encoder.parameters()))
    assert torch.equal(stats, net[1].running_mean)


def test_checkpoint_state_holds_what_restore_puts_back() -> None:
    net = _net()
    opt = make_optimizer(net, 1e-2)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, [2])

    class Loader:
        def state_dict(self) -> dict[str, int]:
            return {"epoch": 3, "batch": 1}

    state = checkpoint_state(7, opt, sched, Loader(), schedule={"steps_per_epoch": 5})
    assert set(state) == {"optimizer", "step", "torch_rng", "scheduler", "loader", "schedule"}
    assert state["step"] == 7 and state["loader"] == {"epoch": 3, "batch": 1}
    assert torch.equal(state["torch_rng"], torch.get_rng_state())
    assert set(checkpoint_state(1, opt)) == {"optimizer", "step", "torch_rng"}


@pytest.mark.parametrize("loop", LOOPS)
def test_each_loop_steps_saves_and_freezes_through_the_shared_helpers(loop: str) -> None:
    tree = ast.parse((PACKAGE / loop).read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module == "compass.training"
                for a in n.names}
    assert {"Precision", "optimiser_step", "checkpoint_state", "make_optimizer"} <= imported
    calls = {ast.unparse(n.func) for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
    own = {c for c in calls if c.rsplit(".", 1)[-1] in ("backward", "zero_grad", "requires_grad_") or c == "torch.autocast"}
    assert not own, f"{loop} has a hand-written step: {sorted(own)}"
    long = [f"{n.name} ({n.end_lineno - n.lineno + 1} lines)" for n in ast.walk(tree)
            if isinstance(n, ast.FunctionDef) and n.end_lineno is not None and n.end_lineno - n.lineno + 1 > 65
            and any(isinstance(m, (ast.For, ast.While)) for m in ast.walk(n))]
    assert not long, f"{loop}: loop functions over about 60 lines: {long}"
    # The loop itself (counting, checkpoints, best.json, the stop) is compass.loop's, written once.
    bases = {ast.unparse(b) for n in ast.walk(tree) if isinstance(n, ast.ClassDef) for b in n.bases}
    assert "Loop" in bases, f"{loop} has no compass.loop.Loop"
    names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    raised = {ast.unparse(n.exc.func) for n in ast.walk(tree) if isinstance(n, ast.Raise) and isinstance(n.exc, ast.Call)}
    assert "Stopped" not in raised and "GracefulStop" not in names, f"{loop} stops the run itself"


def test_the_paper_schedule_counts_epochs_as_memdpc_and_decays_in_steps() -> None:
    """The paper scale: 600 epochs of one clip per trajectory. TartanAir's 1,037 trajectories in
    batches of 16 on one GPU are 65 steps an epoch, 39,000 steps in all, the learning rate x0.1
    after epochs 300 and 400; counted in clips (250,000 of 4 frames, 15,625 batches) it would be
    9.4 million steps."""
    from compass.config import PRESET_CONFIGS
    from compass.training import Schedule

    o = PRESET_CONFIGS["paper"].optim
    plan = Schedule.of(o.epochs, o.epoch_unit, 15_625, 1_037, 16, 1, o.max_steps, o.lr_milestones, o.lr_gamma)
    assert (plan.steps_per_epoch, plan.total, plan.milestones) == (65, 39_000, (19_500, 26_000))
    assert plan.lr_at(0, 1e-3) == 1e-3 and plan.lr_at(19_500, 1e-3) == pytest.approx(1e-4)
    assert plan.lr_at(26_000, 1e-3) == pytest.approx(1e-5)
    assert Schedule.of(o.epochs, "clips", 15_625, 1_037, 16).total == 9_375_000
    assert Schedule.of(600, "trajectories", 0, 1_037, 16, world_size=4).steps_per_epoch == 17
    assert "39000 steps" in plan.describe(o.epochs, o.epoch_unit)
