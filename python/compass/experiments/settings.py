"""The sizes of an experiment: ``quick`` (minutes, for the test suite), ``full`` (at most an hour
on 2 CPU cores per experiment) and ``gpu`` (the paper's scale, for a CUDA machine)."""

from __future__ import annotations

from dataclasses import dataclass

from compass.synth.drone import DroneSpec
from compass.synth.kitti import KittiSpec
from compass.synth.racing import RacingSpec
from compass.synth.tartanair import DEFAULT_SPEC, TartanAirSpec

__all__ = ["SCALES", "Scale"]


@dataclass(frozen=True)
class Scale:
    """Every setting an experiment takes from its scale; each method gets the same ones.

    Attributes:
        world: The built-in TartanAir-format world pretraining reads.
        pre_size, pre_width, pre_steps, pre_batch, pre_blocks: Pretraining input (H, W), encoder
            width, optimiser steps, clips per batch and time steps per clip.
        racing, drone, kitti: The downstream sets.
        ft_size, ft_epochs, ft_batch, ft_lr: Fine-tuning input (H, W), epochs, batch, learning
            rate (racing and drone).
        vo_steps: Visual-odometry training steps.
        repeats: Fine-tuning runs per cell (seeds 0, 1, ...), reported as mean and std.
        fractions: Shares of the drone training data (``drone-efficiency``).
    """

    world: TartanAirSpec
    pre_size: tuple[int, int]
    pre_width: float
    pre_steps: int
    pre_batch: int
    pre_blocks: int
    racing: RacingSpec
    drone: DroneSpec
    kitti: KittiSpec
    ft_size: tuple[int, int]
    ft_epochs: int
    ft_batch: int
    ft_lr: float
    vo_steps: int
    repeats: int
    fractions: tuple[float, ...] = (0.1, 0.2, 0.4, 0.6, 0.8, 1.0)


SCALES = {
    "quick": Scale(
        world=TartanAirSpec(envs=("rooms", "city"), difficulties=("Easy",), trajectories=1, frames=24, size=(48, 64)),
        pre_size=(32, 32), pre_width=0.125, pre_steps=6, pre_batch=4, pre_blocks=3,
        racing=RacingSpec(runs=1, frames=14, size=(32, 32)), drone=DroneSpec(runs=3, frames=20, size=(32, 40)),
        kitti=KittiSpec(sequences=11, frames=16, long_m=110.0, size=(32, 96)),
        ft_size=(32, 32), ft_epochs=1, ft_batch=8, ft_lr=1e-3, vo_steps=4, repeats=2, fractions=(0.5, 1.0),
    ),
    # About an hour per experiment on 2 cores: the CPU-sized default pretraining on the default
    # world, downstream sets a little smaller than the defaults.
    "full": Scale(
        world=DEFAULT_SPEC,
        pre_size=(64, 64), pre_width=0.25, pre_steps=300, pre_batch=8, pre_blocks=4,
        racing=RacingSpec(runs=1, frames=120, size=(64, 64)), drone=DroneSpec(runs=8, frames=150, size=(48, 64)),
        kitti=KittiSpec(sequences=11, frames=200, long_m=1000.0, size=(64, 192)),
        ft_size=(48, 48), ft_epochs=4, ft_batch=16, ft_lr=1e-3, vo_steps=600, repeats=5,
    ),
    # The paper's scale for a CUDA machine: 128x128 pretraining at full width, 224x224 fine-tuning.
    "gpu": Scale(
        world=TartanAirSpec(frames=400, size=(240, 320)),
        pre_size=(128, 128), pre_width=1.0, pre_steps=20000, pre_batch=16, pre_blocks=4,
        racing=RacingSpec(), drone=DroneSpec(), kitti=KittiSpec(),
        ft_size=(224, 224), ft_epochs=16, ft_batch=32, ft_lr=1e-4, vo_steps=30000, repeats=5,
    ),
}
