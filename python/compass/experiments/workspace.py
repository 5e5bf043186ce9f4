"""Where an experiment keeps what it made: the built-in sets, pretrained checkpoints and
fine-tuning runs, each in a folder named by its settings, so that a second call (or one after an
interruption) reuses what is there and continues what is not finished. Experiments share the
pretrained checkpoints (``steering-table`` and ``drone-efficiency`` both need COMPASS's)."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from compass.checkpoint import weights_path
from compass.config import PRESET_CONFIGS, PretrainConfig
from compass.experiments.settings import Scale
from compass.finetune.task import RegressionConfig, run
from compass.pretrain import graph_config, train
from compass.synth.common import MARKER
from compass.synth.drone import write_drone
from compass.synth.families import FamilyWorldSpec, write_family_world
from compass.synth.kitti import write_kitti
from compass.synth.racing import RacingSpec, write_racing
from compass.synth.tartanair import TartanAirSpec, write_tartanair
from compass.tasks import get_task
from compass.utils.files import read_csv_numbers, write_json_atomic

__all__ = ["Workspace", "settings_key"]


def settings_key(value: Any) -> str:
    """A short digest of settings, for folder names."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:10]


class Workspace:
    """The folder `root` of an experiment run at `scale` on `device`.

    Args:
        log: Where progress lines go (one per job, with its time).
        scale_name: The scale's name (``quick``, ``full``, ``gpu``).
        world_seeds: The world seeds (units) of the evidence experiments; empty: their
            protocol's (the others use the scale's world).
        allow_dirty: Whether the code running has uncommitted changes to tracked files, allowed
            (recorded in the evidence experiments' rows).
    """

    def __init__(self, root: Path, scale: Scale, device: str = "auto", log: Any = None, scale_name: str = "full",
                 world_seeds: tuple[int, ...] = (), allow_dirty: bool = False) -> None:
        self.root, self.scale, self.device = Path(root), scale, device
        self.scale_name, self.world_seeds, self.allow_dirty = scale_name, world_seeds, allow_dirty
        self.log = log or (lambda text: print(text, file=sys.stderr, flush=True))
        self.jobs = 0

    # ------------------------------------------------------------------ data

    def _data(self, name: str, spec: Any, write: Any) -> Path:
        out = self.root / "data" / f"{name}-{settings_key(asdict(spec))}"
        if not (out / MARKER).is_file():
            started = time.perf_counter()
            write(out, spec, progress=False)
            self.log(f"wrote the {name} set to {out} ({time.perf_counter() - started:.0f} s)")
        return out

    def world(self, spec: TartanAirSpec | FamilyWorldSpec | None = None) -> Path:
        """The built-in world of `spec` (default: the scale's), or a world of appearance families."""
        if isinstance(spec, FamilyWorldSpec):

            return self._data("family-world", spec, write_family_world)

        return self._data("tartanair", spec or self.scale.world, write_tartanair)

    def racing(self, spec: RacingSpec | None = None) -> Path:
        """The racing set of `spec` (default: the scale's)."""

        return self._data("racing", spec or self.scale.racing, write_racing)

    def drone(self) -> Path:

        return self._data("drone", self.scale.drone, write_drone)

    def kitti(self) -> Path:

        return self._data("kitti", self.scale.kitti, write_kitti)

    # ------------------------------------------------------------------ jobs

    def pretrained(self, preset: str, variant: str = "paper", *, steps: int | None = None, width: float | None = None,
                   size: tuple[int, int] | None = None, world: TartanAirSpec | FamilyWorldSpec | None = None,
                   seed: int = 0, save_every: int = 0) -> Path:
        """The final checkpoint of `preset` (graph `variant`) pretrained on the built-in world;
        trained (or finished) on first use. `steps`, `width`, input `size` (H, W) and the `world`
        default to the scale's (``pretraining-study`` changes one at a time); `seed` is the
        pretraining seed (initialisation, sampling, augmentation). ``scratch`` writes its random
        initialisation of that seed. `save_every` > 0 keeps a checkpoint every that many steps
        (a pilot reads them); 0 keeps the run's default."""

        s = self.scale
        steps = s.pre_steps if steps is None else steps
        base = PRESET_CONFIGS["cpu"]
        cfg: PretrainConfig = replace(
            base, preset=preset, graph_variant=variant, width=s.pre_width if width is None else width, device=self.device,
            probe_every=0, seed=seed,
            data=replace(base.data, root=str(self.world(world)),
                         loader=replace(base.data.loader, size=size or s.pre_size, batch_size=s.pre_batch,
                                        num_blocks=s.pre_blocks,
                                        cache_bytes=0 if steps < 50 else base.data.loader.cache_bytes)),
            optim=replace(base.optim, epochs=10_000, max_steps=steps),
        )
        if save_every:
            cfg = replace(cfg, save_every=save_every, keep_last=0)
        out = self.root / "pretrain" / f"{preset}-{variant}-{settings_key(_pretrain_key(cfg))}"
        graph = asdict(graph_config(cfg))
        if not _trained_with(out, graph):  # the code's defaults moved on: the old folder holds another graph
            out = out.with_name(f"{out.name}-g{settings_key(graph)}")
        final = weights_path(out / "checkpoints", 0 if preset == "scratch" else steps)
        if final.is_file():
            return final
        started = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):  # the run's own log stays in its folder
            path = train(cfg, out, resume="auto", progress=False)
        self.log(f"pretrained {preset} ({variant} graph), {steps} steps: {path} ({time.perf_counter() - started:.0f} s)")
        return path

    def finetune(self, name: str, task: str, checkpoint: Path | None, *, split: str = "default", seed: int = 0,
                 data_fraction: float = 1.0, freeze: bool = False, width: float | None = None, lr: float | None = None,
                 racing: RacingSpec | None = None, epochs: int | None = None, val_every: int = 1,
                 lr_milestones: tuple[int, ...] = ()) -> dict[str, Any]:
        """One fine-tuning run (resumed or reused when its folder has it); returns its result
        (``run``'s), ``rows`` (its metrics.csv) and ``out`` (its folder). `width` is a scratch
        encoder's (default: the scale's pretraining width; a checkpoint brings its own); `lr`,
        `epochs` and the `racing` set default to the scale's; `lr_milestones` are the epochs after
        which the rate drops tenfold."""

        s = self.scale
        t = get_task(task)
        data = self.racing(racing) if task == "racing" else self.drone()
        cfg = RegressionConfig(task=task, data=str(data), split=split if split != "default" else t.default_split,
                               checkpoint=str(checkpoint) if checkpoint is not None else None, freeze=freeze,
                               width=s.pre_width if width is None else width, size=s.ft_size, batch_size=s.ft_batch,
                               epochs=s.ft_epochs if epochs is None else epochs, lr=s.ft_lr if lr is None else lr,
                               loss=t.defaults.loss, data_fraction=data_fraction, seed=seed, device=self.device,
                               keep_last=1, val_every=val_every, lr_milestones=lr_milestones)
        # Named by the settings alone: experiments that need the same run share it.
        out = self.root / "finetune" / f"{task}-{settings_key(asdict(cfg))}"
        done = out / "result.json"
        if done.is_file():
            return dict(json.loads(done.read_text()))
        started = time.perf_counter()
        result: dict[str, Any] = dict(run(cfg, out, log=lambda _: None))
        result["rows"] = read_csv_numbers(out / "metrics.csv")
        result["out"] = str(out)
        write_json_atomic(done, result)
        self.jobs += 1
        key = t.primary
        self.log(f"{name}: {task} {cfg.split} seed {seed}: test {key} {result[f'test_{key}']:.4f} at the epoch chosen "
                 f"on validation (constant {result[f'const_test_{key}']:.4f}) ({time.perf_counter() - started:.0f} s)")
        return result


def _trained_with(out: Path, graph: dict[str, Any]) -> bool:
    """Whether the run folder `out` is empty or its config.json records `graph` (a folder named by
    the settings alone may hold a run of an older build whose graph defaults differed)."""
    config = out / "config.json"
    if not config.is_file():
        return True
    recorded = json.loads(config.read_text()).get("graph")
    return recorded is None or json.loads(json.dumps(recorded)) == json.loads(json.dumps(graph))


def _pretrain_key(cfg: PretrainConfig) -> dict[str, Any]:
    """The settings a pretraining's folder is named by, as this workspace first recorded them:
    fields added to ``PretrainConfig`` since (``init``) are left out while at their defaults, and
    ``keep_last`` (which only prunes old checkpoints) is left at 0, so that a finished pretraining
    is found again after a release adds a field or changes a runtime default."""
    d = asdict(cfg)
    if d.get("init") is None:
        d.pop("init", None)
    d["keep_last"] = 0
    return d
