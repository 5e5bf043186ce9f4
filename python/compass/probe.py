"""Online downstream probes: whether the representation is getting better, not only the loss.

Every ``--probe-every`` steps pretraining encodes three held-out task sets with its frozen
encoders, fits a linear head by ridge regression (closed form, on standardised features, its
penalty chosen by leave-one-out error) on one part and logs its error on the other:

- ``probe_steering``: the last frame's steering of 2-frame RGB clips of a small built-in racing
  set (``compass.synth.racing``), fitted on the training part of each track and scored on its
  validation part (L1, steering in [0, 1]); ``probe_steering_const`` is the training median's
  error.
- ``probe_egomotion``: the camera's motion from frame t to t+1 (body-frame translation and
  rotation vector) from the flow of t -> t+1 in the pretraining data, fitted on three quarters of
  its trajectories and scored on the rest; the error is the mean absolute error of the six
  targets standardised by the fit part (``probe_egomotion_const`` is the constant predictor's).
- ``probe_depth``: the layout of the scene's depth from RGB: the mean inverse depth of each
  quadrant of 2-frame RGB clips of the pretraining data (depth read from its files, not from the
  network), fitted and scored on the same trajectories as ``probe_egomotion``, standardised the
  same way. It is the probe that tells a pretrained encoder from a random one at the CPU-sized
  default: a random encoder's features change with each environment's colours and textures, so a
  head fitted on some trajectories does worse than the constant on the others; the spatial loss
  ties RGB to depth, and the pretrained encoder's head carries over.

Each probe's features are computed once per call in eval mode and under ``no_grad``; the
features' dimension is the encoder's (a few hundred), so a fit is one small linear solve.
Beside each error the run logs ``probe_<name>_random``, the same probe on the run's network at
its initialisation: an error below it is what pretraining taught the encoder.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from compass.data.clips import ClipBatches, annotated_clips
from compass.data.flow import available_streams
from compass.data.loader import LoaderConfig, TorchClipLoader, open_dataset
from compass.errors import LoaderError
from compass.geometry import matrix_to_rotvec, quat_to_matrix
from compass.linear_probe import RIDGES, encode, fit_ridge_loo
from compass.synth.common import MARKER
from compass.synth.racing import RacingSpec, write_racing
from compass.synth.tartanair import default_root
from compass.tasks import get_task
from compass.utils.images import rgb_to_float

__all__ = ["Probe", "ProbeSet", "build_probe", "default_racing", "depth_layout_set", "egomotion_set", "ridge_error",
           "steering_set"]

@dataclass(frozen=True)
class ProbeSet:
    """Inputs and targets of one probe, split into the part fitted and the part scored.

    Attributes:
        name: Metric name (``probe_<name>`` in metrics.csv).
        modality: The encoder that sees the inputs.
        fit_x, test_x: Model inputs, (N, C, T, H, W) float32 as the encoder takes them.
        fit_y, test_y: Targets, (N, K).
        standardise: Score the error on targets standardised by the fit part.
    """

    name: str
    modality: str
    fit_x: torch.Tensor
    fit_y: np.ndarray
    test_x: torch.Tensor
    test_y: np.ndarray
    standardise: bool = False

    def constant_error(self) -> float:
        """The error of the fit part's median (what needs no learning)."""
        scale = self.fit_y.std(axis=0) + 1e-8 if self.standardise else 1.0
        return float((np.abs(self.test_y - np.median(self.fit_y, axis=0)) / scale).mean())


def ridge_error(fit_f: np.ndarray, fit_y: np.ndarray, test_f: np.ndarray, test_y: np.ndarray, standardise: bool,
                ridges: Sequence[float] = RIDGES) -> float:
    """Mean absolute test error of the ridge head :func:`compass.linear_probe.fit_ridge_loo`
    fits on the fit part (on targets standardised by the fit part where `standardise`)."""
    pred = fit_ridge_loo(fit_f, fit_y, ridges).predict(test_f)
    scale = fit_y.std(axis=0) + 1e-8 if standardise else 1.0
    return float((np.abs(pred - test_y) / scale).mean())


def _features(encoder: torch.nn.Module, x: torch.Tensor, device: torch.device, batch: int = 64) -> np.ndarray:
    return encode(encoder, (x[i:i + batch] for i in range(0, len(x), batch)), device)


class Probe:
    """The probes of a run; calling it with the model returns their errors."""

    def __init__(self, sets: Sequence[ProbeSet]) -> None:
        self.sets = list(sets)
        self.constants = {f"probe_{s.name}_const": s.constant_error() for s in self.sets}

    def __call__(self, model: Any, device: torch.device) -> dict[str, float]:
        was_training = model.training
        model.eval()
        out: dict[str, float] = {}
        try:
            with torch.no_grad():
                for s in self.sets:
                    if s.modality not in model.encoders:
                        continue
                    out[f"probe_{s.name}"] = self._error(model.encoders[s.modality], s, device)
        finally:
            model.train(was_training)
        return out

    def random_reference(self, model: Any, device: torch.device) -> dict[str, float]:
        """``probe_<name>_random``: each probe's error on `model`'s encoders, which the caller
        passes untrained (the run's initialisation, before any update): what a fixed random
        encoder of the same network reaches, the line a logged error has to go below to show
        that pretraining taught the encoder something the task needs.

        (Its batch-norm statistics are left as initialised: re-estimated on the probe's inputs,
        the random encoder scored worse than as initialised in the runs tried, so that
        reference would flatter the trained encoder.)"""
        return {f"{k}_random": v for k, v in self(model, device).items()}

    @staticmethod
    def _error(encoder: torch.nn.Module, s: ProbeSet, device: torch.device) -> float:
        return ridge_error(_features(encoder, s.fit_x, device), s.fit_y, _features(encoder, s.test_x, device), s.test_y,
                           s.standardise)


def steering_set(root: Path, size: tuple[int, int], clips: int = 256, split: str = "seen") -> ProbeSet:
    """The steering probe on a racing set, at most `clips` clips a part, evenly spaced. The
    ``seen`` split (fit on the training part of each track, score on its validation part) by
    default: at a
    probe's size, unseen tracks are beyond what even supervised training reaches, so the probe
    would not move."""

    task = get_task("racing")
    parts = []
    for ann in task.annotations[split][:2]:  # fitted on training, scored on validation: test stays unseen
        all_clips = annotated_clips(root, ann, task.target, task.clip_len)
        keep = np.linspace(0, len(all_clips) - 1, min(clips, len(all_clips))).round().astype(int)
        batches = ClipBatches(root, [all_clips[i] for i in keep], size, 64, threads=1, outputs=1)
        xs, ys = [], []
        try:
            for x, y, index in batches:
                order = np.argsort(index)
                xs.append(x[order])
                ys.append(y.numpy()[order])
        finally:
            batches.close()
        parts.append((torch.cat(xs), np.concatenate(ys).astype(np.float64)))
    (fit_x, fit_y), (test_x, test_y) = parts
    return ProbeSet("steering", "rgb", fit_x, fit_y, test_x, test_y)


def egomotion_set(root: str | Path, size: tuple[int, int], flow_scale: float, clips: int = 384, seed: int = 1234,
                  flow_source: str = "auto") -> ProbeSet:
    """The ego-motion probe: flow of frame t -> t+1 and the camera's motion over it, from the
    posed trajectories of a dataset (TartanAir layout or a manifest with poses) that have flow
    as the run reads it: files, or flow derived from depth and poses (`flow_source`, as
    pretraining's).

    Raises:
        ValueError: No trajectory has poses and flow (the message says which of them is missing).
    """

    every = open_dataset(root, on_error="skip").trajectories()  # every stream: depth too, to derive flow from
    posed = [t for t in every if t["num_poses"]]
    ids = [t["id"] for t in posed if "flow" in available_streams(t, flow_source)]
    if not ids:
        derive = "" if flow_source == "files" else ", or depth, poses and intrinsics to derive it from"
        lacking = "poses" if not posed else f"flow (files{derive})"
        raise ValueError(f"{root}: the ego-motion probe needs posed flow; no trajectory has {lacking}")
    dataset = open_dataset(root, trajectories=ids, on_error="skip")
    config = LoaderConfig(modalities=("flow",), batch_size=64, num_blocks=1, block_len=1, size=size, seed=seed,
                          flow_scale=flow_scale, drop_last=False, num_threads=1, flow_source=flow_source)
    loader = TorchClipLoader(dataset, config)
    poses = [np.array(dataset.poses(i)) for i in range(len(dataset))]
    xs: list[torch.Tensor] = []
    ys: list[np.ndarray] = []
    trajs: list[int] = []
    for batch in _batches(loader, lambda: len(xs) >= clips):
        for b in range(batch["flow"].shape[0]):
            t, f = int(batch["traj_index"][b]), int(batch["frames"][b, 0, 0])
            p = poses[t]
            if f + 1 >= len(p):
                continue
            ra, rb = quat_to_matrix(p[f, 3:]), quat_to_matrix(p[f + 1, 3:])
            motion = np.concatenate([ra.T @ (p[f + 1, :3] - p[f, :3]), matrix_to_rotvec((ra.T @ rb)[None])[0]])
            xs.append(batch["flow"][b, 0])
            ys.append(motion)
            trajs.append(t)
    return _split_by_trajectory("egomotion", "flow", torch.stack(xs), np.array(ys), trajs,
                                f"{root}: the ego-motion probe needs posed flow")


def _batches(loader: Any, enough: Callable[[], bool]) -> Iterator[dict[str, Any]]:
    """`loader`'s batches until `enough()` holds after one; the loader is closed at the end."""
    try:
        for batch in loader:
            yield batch
            if enough():
                return
    finally:
        loader.close()


def _split_by_trajectory(name: str, modality: str, x: torch.Tensor, y: np.ndarray, trajs: Sequence[int],
                         needs: str) -> ProbeSet:
    """A probe set scored on every fourth trajectory (the last one when there are fewer than
    four) and fitted on the others, so that the head is scored on trajectories it was not fitted
    on; errors on targets standardised by the fit part. Raises ValueError (`needs`, then "in at
    least two trajectories") when the samples come from fewer than two."""
    if len(set(trajs)) < 2:
        raise ValueError(f"{needs} in at least two trajectories")
    test = np.array([t % 4 == 3 for t in trajs]) if len(set(trajs)) >= 4 else np.array([t == max(trajs) for t in trajs])
    fit_rows, test_rows = torch.from_numpy(~test), torch.from_numpy(test)
    return ProbeSet(name, modality, x[fit_rows], y[~test], x[test_rows], y[test], standardise=True)


# Depth nearer than this (metres) counts as this near: one pixel on a wall cannot dominate a mean.
NEAREST_DEPTH = 0.1


def depth_layout_set(root: str | Path, size: tuple[int, int], clips: int = 768, seed: int = 1234) -> ProbeSet:
    """The depth-layout probe: 2-frame RGB clips of a dataset with depth, and the mean inverse
    depth (1/m) of each quadrant of the image over the clip's two frames."""

    dataset = open_dataset(root, modalities=["rgb", "depth"])
    config = LoaderConfig(modalities=("rgb", "depth"), batch_size=64, num_blocks=1, block_len=2, size=size, seed=seed,
                          depth_scale=1.0, depth_max=None, drop_last=False, num_threads=1)
    loader = TorchClipLoader(dataset, config)
    xs: list[torch.Tensor] = []
    ys: list[np.ndarray] = []
    trajs: list[int] = []
    for batch in _batches(loader, lambda: len(trajs) >= clips):
        xs.append(rgb_to_float(batch["rgb"])[:, 0])  # (B, C, 2, H, W): one block of two frames
        inverse = 1.0 / batch["depth"][:, 0, 0].float().clamp(min=NEAREST_DEPTH)  # (B, 2, H, W)
        quadrants = torch.nn.functional.adaptive_avg_pool2d(inverse.mean(dim=1, keepdim=True), 2).flatten(1)
        ys.append(quadrants.double().numpy())
        trajs.extend(int(t) for t in batch["traj_index"])
    return _split_by_trajectory("depth", "rgb", torch.cat(xs), np.concatenate(ys), trajs,
                                f"{root}: the depth probe needs RGB and depth")


def default_racing(progress: bool = False) -> Path:
    """The racing set of the steering probe (9 tracks, 60 frames each at 64x64, about 10 s to
    write), generated on first use beside the built-in world and reused."""
    import json

    spec = RacingSpec(runs=1, frames=60, size=(64, 64))
    root = default_root().parent / f"builtin-racing-probe-v{spec.version}"
    marker = root / MARKER
    if marker.is_file() and json.loads(marker.read_text()).get("frames") == spec.frames:
        return root
    return write_racing(root, spec, progress=progress)


def build_probe(modalities: Sequence[str], data_root: str | Path, size: tuple[int, int], flow_scale: float,
                clips: int = 256, log: Any = print, flow_source: str = "auto") -> Probe | None:
    """The probes a run's encoders can take: steering, and depth layout when its data has depth,
    for an RGB encoder; ego-motion when it has a flow encoder and its data has poses. None when
    none applies. `clips` bounds the steering and ego-motion sets; the depth set keeps its own
    768, the size at which its ordering was measured."""

    sets = []
    if "rgb" in modalities:
        log("steering probe: on the built-in racing set (pretraining data has no steering labels); depth and "
            f"ego-motion probes: on {data_root}")
        sets.append(steering_set(default_racing(), size, clips))
        try:
            sets.append(depth_layout_set(data_root, size))
        except (LoaderError, ValueError) as e:
            log(f"no depth probe: {e}")
    if "flow" in modalities:
        try:
            sets.append(egomotion_set(data_root, size, flow_scale, clips, flow_source=flow_source))
        except (LoaderError, ValueError) as e:
            log(f"no ego-motion probe: {e}")
    return Probe(sets) if sets else None
