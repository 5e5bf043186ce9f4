"""Devices, and distributed helpers over PyTorch's own engine (torchrun +
DistributedDataParallel)."""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

__all__ = ["gather_with_grad", "init_from_env", "is_main", "pick_device", "rank", "world_size"]


def pick_device(name: str) -> torch.device:
    """``auto`` (CUDA when available), ``cpu`` or ``cuda``.

    Raises:
        ValueError: ``cuda`` without a CUDA device.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available")
    return torch.device(name)


def init_from_env(device: torch.device) -> bool:
    """Joins the process group torchrun describes (``WORLD_SIZE`` > 1): NCCL on CUDA, gloo on
    the CPU. Returns whether training is distributed."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist.is_initialized()
    dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return True


def rank() -> int:
    return dist.get_rank() if dist.is_initialized() else 0


def world_size() -> int:
    return dist.get_world_size() if dist.is_initialized() else 1


def is_main() -> bool:
    return rank() == 0


def gather_with_grad(x: torch.Tensor) -> torch.Tensor:
    """All ranks' `x` concatenated along dim 0, with gradients flowing back to each rank's part
    (torch.distributed.nn's all_gather; a plain all_gather would cut them)."""
    if not dist.is_initialized() or dist.get_world_size() == 1:
        return x
    from torch.distributed.nn.functional import all_gather

    return torch.cat(all_gather(x), dim=0)  # type: ignore[no-untyped-call]
