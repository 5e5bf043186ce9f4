"""The pieces every training loop of the package shares, so that pretraining, fine-tuning and
visual odometry have one shape: a short loop over epochs that calls a one-epoch function, and
inside it one :func:`optimiser_step` per batch.

- :class:`Precision`: where a run computes and in which precision (one policy for every loop).
- :func:`make_optimizer`: Adam over the parameters that train.
- :func:`optimiser_step`: autocast forward, backward, optimiser step (and a gradient scaler,
  where one is given).
- :func:`freeze` and :func:`train_mode`: an encoder trained no further, with its batch-norm
  statistics those it was trained with.
- :func:`checkpoint_state`: the training state a checkpoint holds besides the weights, the one
  layout :mod:`compass.checkpoint` restores.
- :func:`progress`: the one progress bar (tqdm on stderr).
- :class:`NonFiniteLoss` (raised by :func:`optimiser_step`): a loss that turned NaN or inf stops
  the run at that step, before anything after it is saved.
- :class:`GracefulStop`: SIGTERM, SIGINT and SIGHUP ask the loop to finish its step, write a
  checkpoint and exit with a line saying how to resume.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
from torch import nn

from compass.config import LAYOUTS, PRECISIONS
from compass.utils.dist import pick_device

__all__ = ["GracefulStop", "NonFiniteLoss", "Precision", "Schedule", "Stopped", "checkpoint_state", "freeze", "make_optimizer", "set_lr",
           "optimiser_step", "progress", "train_mode"]


class NonFiniteLoss(ValueError):
    """The loss of a step is NaN or inf: the run stops there (nothing after it is saved)."""


class Stopped(Exception):
    """A signal stopped the run after a checkpoint was written; the message says how to resume."""


class GracefulStop:
    """While active (a ``with`` block in the main thread), SIGTERM, SIGINT and SIGHUP set
    :attr:`signal` instead of killing the process; the training loop looks at it after each
    step, writes a checkpoint and raises :class:`Stopped`. A second signal of the same kind
    acts at once, as usual."""

    SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGTERM", "SIGINT", "SIGHUP")) if s is not None)

    def __init__(self) -> None:
        self.signal: str | None = None
        self._old: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal is not None:  # asked twice: do as the default would
            signal.signal(signum, self._old.get(signum, signal.SIG_DFL))
            signal.raise_signal(signum)
        self.signal = signal.Signals(signum).name

    def __enter__(self) -> GracefulStop:
        import threading

        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old.clear()




ModuleT = TypeVar("ModuleT", bound=nn.Module)




def fast_layout(model: ModuleT, device: torch.device, layout: str = "auto") -> ModuleT:
    """`model` with its 3-D convolutions' weights channels-last where `layout` says so: ``auto``
    on the CPU only, the layout oneDNN's kernels prefer (their outputs follow), the steps 1.1-1.3x
    faster (benches/RESULTS.md); ``channels-last`` on any device (cuDNN has channels-last 3-D
    kernels too; ``benches/gpu_check.sh`` times it there, nothing here has measured it);
    ``contiguous`` never. The same computation up to float32 rounding, which is a few times the
    contiguous layout's against a float64 reference (``tests/test_precision.py``). Returns
    `model`, changed in place."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if layout == "channels-last" or (layout == "auto" and device.type == "cpu"):
        for m in model.modules():
            if isinstance(m, nn.Conv3d):
                m.to(memory_format=torch.channels_last_3d)
    return model


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes in bfloat16 natively (AMX or AVX-512 BF16, from the kernel's
    CPU flags): only there does bfloat16 autocast make a CPU step faster; elsewhere oneDNN
    emulates it, slower than float32."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


@dataclass(frozen=True)
class Precision:
    """The device a run computes on and whether it autocasts to bfloat16.

    ``precision="auto"`` (the default) autocasts on CUDA unless ``amp`` is off, and on a CPU that
    computes bfloat16 natively (AMX or AVX-512 BF16; ``amp_cpu`` asks for it on any CPU);
    ``fp32`` never autocasts and ``bf16`` always does.
    """

    device: torch.device
    bf16: bool

    @classmethod
    def choose(cls, device: str, amp: bool = True, amp_cpu: bool = False, precision: str = "auto") -> Precision:
        """The policy for a run's ``--device`` (``auto``, ``cpu``, ``cuda``) and precision flags.

        Raises:
            ValueError: ``cuda`` without a CUDA device, or an unknown `precision`.
        """
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        dev = pick_device(device)
        if precision != "auto":
            return cls(dev, precision == "bf16")
        return cls(dev, amp and (dev.type == "cuda" or amp_cpu or cpu_has_native_bf16()))

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        """The context a forward pass runs in."""
        if not self.bf16:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)


@dataclass(frozen=True)
class Schedule:
    """A run's length and learning rate in optimiser steps, from epochs in either unit.

    Attributes:
        steps_per_epoch: Steps of one epoch.
        total: Steps of the run.
        milestones: Steps after which the learning rate decays.
        gamma: The factor of each decay.
    """

    steps_per_epoch: int
    total: int
    milestones: tuple[int, ...] = ()
    gamma: float = 0.1

    @staticmethod
    def of(epochs: int, unit: str, batches: int, trajectories: int, batch_size: int, world_size: int = 1,
           max_steps: int | None = None, milestones: tuple[int, ...] = (), gamma: float = 0.1) -> Schedule:
        """`epochs` of `unit`: ``clips`` (the loader's `batches` per epoch) or ``trajectories``
        (one clip of each of `trajectories`, in batches of `batch_size` on each of `world_size`
        processes, rounded up, as MemDPC's epoch of one clip per video)."""
        per_epoch = batches if unit == "clips" else max(1, math.ceil(trajectories / (batch_size * world_size)))
        total = epochs * per_epoch
        if max_steps is not None:
            total = min(total, max_steps)
        return Schedule(per_epoch, total, tuple(m * per_epoch for m in milestones), gamma)

    def lr_at(self, step: int, base: float) -> float:
        """The learning rate of the step after `step` steps."""
        return base * self.gamma ** sum(step >= m for m in self.milestones)

    def describe(self, epochs: int, unit: str) -> str:
        what = "every clip" if unit == "clips" else "one clip per trajectory"
        decay = (f"; learning rate x{self.gamma:g} after steps {', '.join(map(str, self.milestones))}"
                 if self.milestones else "")
        if self.total < epochs * self.steps_per_epoch:  # --max-steps ends it
            return (f"{self.total} steps ({self.total / self.steps_per_epoch:.2f} epoch(s) of {what}, "
                    f"{self.steps_per_epoch} step(s) each){decay}")
        return f"{epochs} epoch(s) of {what}, {self.steps_per_epoch} step(s) each: {self.total} steps{decay}"


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        if group["lr"] != lr:
            group["lr"] = lr


def make_optimizer(model: nn.Module, lr: float, weight_decay: float = 0.0) -> torch.optim.Adam:
    """Adam over the parameters of `model` that train (a frozen encoder's are left out).

    The fused implementation updates every parameter in one kernel: on the CPU-sized default
    pretraining it takes a quarter of the per-tensor loop's time (benches/JOURNAL-2026-12.md).
    """
    params = [p for p in model.parameters() if p.requires_grad]
    return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=True)


def optimiser_step(optimizer: torch.optim.Optimizer, precision: Precision, loss_of: Callable[[], torch.Tensor],
                   scaler: torch.amp.GradScaler | None = None) -> torch.Tensor:
    """One training step: `loss_of()` (the forward pass and the loss) under the run's autocast,
    backward, and the optimiser's step; returns the loss, detached.

    Raises:
        NonFiniteLoss: The loss is NaN or inf (no update is made).

    `scaler` (float16 runs only; bfloat16 needs none) scales the loss and unscales the
    gradients before the step.
    """
    with precision.autocast():
        loss = loss_of()
    if not bool(torch.isfinite(loss.detach()).all()):
        raise NonFiniteLoss(f"the loss is {float(loss.detach())}: training stopped before this step's update (lower "
                            "--lr, check the data with python -m compass.data.verify, or resume from an earlier checkpoint)")
    optimizer.zero_grad(set_to_none=True)
    if scaler is None:
        loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
    else:
        scaler.scale(loss).backward()  # type: ignore[no-untyped-call]
        scaler.step(optimizer)
        scaler.update()
    return loss.detach()


def freeze(module: nn.Module) -> None:
    """Trains `module` no further: its parameters get no gradient (see :func:`train_mode` for
    its batch-norm statistics)."""
    for p in module.parameters():
        p.requires_grad_(False)


def train_mode(model: nn.Module, frozen: nn.Module | None = None) -> None:
    """Puts `model` in training mode, except `frozen` (a frozen encoder): its batch norm keeps
    the statistics it was trained with rather than drifting to the task's batches."""
    model.train()
    if frozen is not None:
        frozen.eval()


def checkpoint_state(step: int, optimizer: torch.optim.Optimizer, scheduler: Any = None, loader: Any = None,
                     **extra: Any) -> dict[str, Any]:
    """What a checkpoint keeps besides the weights (``compass.checkpoint.restore`` puts it back):
    the count reached, the optimiser, torch's RNG, and where given the learning-rate schedule
    and the loader's position; `extra` entries are kept as they are."""
    state: dict[str, Any] = {"optimizer": optimizer.state_dict(), "step": step, "torch_rng": torch.get_rng_state()}
    if scheduler is not None:
        state["scheduler"] = scheduler.state_dict()
    if loader is not None:
        state["loader"] = loader.state_dict()
    return state | extra


def progress(total: int, initial: int = 0, desc: str = "", unit: str = "step", enabled: bool = True,
             leave: bool = True) -> Any:
    """A tqdm bar on stderr counting to `total`; None when disabled (callers test for None, so a
    quiet run needs no tqdm). Callers ``update(1)`` it per step and ``close()`` it at the end."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr, leave=leave)
