"""``python -m compass.pretrain``: COMPASS pretraining (or a baseline) on any dataset the loader
reads, on the CPU by default, on many GPUs with ``torchrun --nproc-per-node N -m
compass.pretrain``.

With no arguments it pretrains the ``compass`` preset on the built-in world (generated once)
at a CPU-sized configuration, prints the losses as they fall, and ends with the path of the
final checkpoint.
"""

from __future__ import annotations

import csv
import hashlib
import os
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch

from compass.config import PretrainConfig
from compass.data.flow import available_streams
from compass.data.loader import TorchClipLoader, open_dataset
from compass.data.prepare import summary as prepared_summary
from compass.errors import LoaderError
from compass.loop import Loop
from compass.methods import config_from_sidecar, method_config, variant_config
from compass.models.graph import GraphConfig, MultimodalGraph
from compass.plots import plot_curves
from compass.pretrain_cli import base_config, build_parser, with_flags
from compass.probe import build_probe
from compass.runs import RunFolder, parse_resume
from compass.synth import default_dataset
from compass.training import Precision, Schedule, Stopped, checkpoint_state, fast_layout, make_optimizer, optimiser_step, set_lr
from compass.utils import dist
from compass.utils.cli import fail
from compass.utils.provenance import git_commit
from compass.utils.settings import runtime_settings
from compass.weights import load_into

__all__ = ["main", "train"]


def weights_digest(model: torch.nn.Module) -> str:
    """A digest of the parameters (not the BatchNorm running statistics, which each rank
    updates from its own last batch after DDP broadcast rank 0's)."""
    h = hashlib.sha256()
    for k, v in sorted(model.named_parameters()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def plot_losses(csv_path: Path, png: Path) -> None:
    """Loss curves (PNG) from the metrics CSV, with the downstream probes' errors below."""
    rows = list(csv.DictReader(csv_path.open()))
    if rows:
        probes = [k for k in rows[0] if k.startswith("probe_") and k != "probe_seconds"]
        plot_curves(rows, "step", [k for k in rows[0] if k.startswith("loss")], png, "InfoNCE loss",
                    extra=[(probes, "probe error (lower is better)")])


def graph_config(cfg: PretrainConfig) -> GraphConfig:
    """The graph a run trains: its preset, with the run's variant, options and overrides.

    Raises:
        ValueError: An unknown variant or option value.
    """
    # The run's settings that override the preset's graph, by the graph's names for them.
    weights = None if cfg.loss_weights is None else {**method_config(cfg.preset).weights, **cfg.loss_weights}
    named: dict[str, Any] = {"spatial": cfg.spatial, "temporal": cfg.temporal, "losses": cfg.objectives, "weights": weights}
    overrides: dict[str, Any] = {"width": cfg.width, **(cfg.graph_options or {}),
                                 **{k: v for k, v in named.items() if v is not None}}
    graph = variant_config(cfg.preset, cfg.graph_variant, **overrides)
    # An objective of weight 0 is not trained (config.json then lists what is); a run of a
    # method that trains must keep one, or its loss could not depend on the weights.
    trained = tuple(name for name in graph.losses if graph.weights.get(name, 1.0) != 0)
    if method_config(cfg.preset).losses and not trained:
        given = f" (weights {dict(graph.weights)})" if graph.losses else ""
        raise ValueError(f"preset {cfg.preset!r} with objectives {list(graph.losses)}{given} trains nothing: its loss "
                         "cannot depend on the weights; name one with --objectives (m, s, sm) and a non-zero weight, "
                         "or use --preset scratch for an untrained network")
    return graph if trained == graph.losses else replace(graph, losses=trained)


def check_graph(run: RunFolder, step: int, graph: GraphConfig) -> None:
    """Refuses to resume checkpoint `step` into another graph than the one it was trained with
    (the settings may match while the code's defaults moved on).

    Raises:
        ValueError: They differ; the message names each differing setting.
    """
    weights = run.weights(step)
    trained = config_from_sidecar(run.sidecar(step))  # a damaged sidecar: --resume auto skips it
    if trained != graph:
        diff = [f"{k}: {getattr(trained, k)!r} in the checkpoint, {getattr(graph, k)!r} now"
                for k in asdict(graph) if getattr(trained, k) != getattr(graph, k)]
        raise ValueError(f"{weights.with_suffix('.json')}: the checkpoint was trained with another graph "
                         f"({'; '.join(diff)}); pass the same settings (e.g. --graph-variant legacy), another --out, "
                         "or --resume none")


def resume_run(run: RunFolder, resume: str | int, model: torch.nn.Module, optimizer: torch.optim.Optimizer, loader: Any,
               graph: GraphConfig, schedule: dict[str, int]) -> dict[str, Any] | None:
    """Restores the checkpoint `resume` names (``auto``: the newest that can be read, skipping
    damaged ones; ``none``; a step number) and returns its training state, or None.

    Raises:
        ValueError: The checkpoint was trained with another graph, other settings, or a schedule
            (steps per epoch, processes, batch size) that this run would not continue; or
            `resume` is not auto, none or a step.
    """
    def check(step: int, state: dict[str, Any]) -> None:
        check_graph(run, step, graph)

    def same_schedule(step: int, state: dict[str, Any]) -> None:
        recorded = state.get("schedule")
        if recorded is not None and recorded != schedule:
            diff = ", ".join(f"{k} {recorded.get(k)} -> {v}" for k, v in schedule.items() if recorded.get(k) != v)
            raise ValueError(f"{run.out}: step {step} was trained with another schedule ({diff}); the loader's "
                             "position would not carry over: use the same --batch-size, --blocks, --data and processes, "
                             "or another --out")

    # The graph first (its message is the most specific), then the settings, then the schedule.
    return run.resume(resume, model, optimizer, loader, check=check, after=same_schedule)


class PretrainRun(Loop):
    """One pretraining run as it trains (built by :func:`_start`): a step per batch, the losses,
    speed and (on their steps) the probes in each metrics row, a checkpoint every ``save_every``
    steps or (``save_every`` 0) at each epoch's end."""

    def __init__(self, cfg: PretrainConfig, out: Path, precision: Precision, model: MultimodalGraph,
                 net: torch.nn.Module, optimizer: torch.optim.Optimizer, loader: TorchClipLoader, folder: RunFolder,
                 meta: dict[str, Any], schedule: dict[str, int], plan: Schedule, step: int) -> None:
        super().__init__(folder, model, step, plan.total)
        self.cfg, self.out, self.precision, self.graph = cfg, out, precision, model
        self.net = net  # the model as trained: wrapped by DDP and torch.compile where asked
        self.optimizer, self.loader, self.meta, self.schedule, self.plan = optimizer, loader, meta, schedule, plan
        self.probe: Any = None
        self.probe_refs: dict[str, float] = {}
        self.writer: Any = None
        self.skipped_logged = 0  # the loader's skipped-clip messages already in OUT/skipped.log
        self._t_wait, self._waited = 0.0, 0.0

    @property
    def main_rank(self) -> bool:
        return dist.rank() == 0

    def items(self) -> Iterator[dict[str, Any]]:
        """The loader's next epoch, timing how long each batch was waited for."""
        t = time.perf_counter()
        for batch in self.loader:
            self._t_wait, self._waited = t, time.perf_counter() - t
            yield batch
            t = time.perf_counter()

    def train(self, batch: dict[str, Any]) -> dict[str, Any] | None:
        if batch["same_moment"].shape[0] == 0:  # on_error="skip" left no clip of this batch
            if dist.world_size() > 1:  # the other ranks would wait for this one's gradients forever
                raise ValueError(f"rank {dist.rank()}: every clip of batch {batch['index']} was skipped as broken")
            return None
        losses: dict[str, torch.Tensor] = {}

        def loss_of() -> torch.Tensor:
            losses.update(self.net(batch))
            return losses["loss"]

        set_lr(self.optimizer, self.plan.lr_at(self.count, self.cfg.optim.lr))
        optimiser_step(self.optimizer, self.precision, loss_of)
        elapsed = max(time.perf_counter() - self._t_wait, 1e-9)
        clips = batch["rgb"].shape[0] * dist.world_size() if "rgb" in batch else 0
        row: dict[str, Any] = {"epoch": self.loader.epoch, **{k: round(float(v.detach()), 6) for k, v in losses.items()},
                               "clips_per_s": round(clips / elapsed, 2), "wait_share": round(self._waited / elapsed, 4)}
        if self.precision.device.type == "cuda":  # the most GPU memory the run has held so far
            row["gpu_mem_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 3)
        return row

    def score(self, row: dict[str, Any], due: bool) -> dict[str, Any]:
        """The row, with the probes' errors on their steps (the first, every ``probe_every``, the last)."""
        if self.probe is None:
            return row
        row |= dict.fromkeys([*[f"probe_{s.name}" for s in self.probe.sets], *self.probe_refs, "probe_seconds"], "")
        if self.count == 1 or self.count % self.cfg.probe_every == 0 or self.count == self.total:
            t_probe = time.perf_counter()
            row |= {k: round(v, 6) for k, v in {**self.probe(self.graph, self.precision.device), **self.probe_refs}.items()}
            row["probe_seconds"] = round(time.perf_counter() - t_probe, 3)
        return row

    def report(self, row: dict[str, Any]) -> None:
        if self.writer is not None:
            for k, v in row.items():
                if k not in ("step", "epoch") and v != "":
                    self.writer.add_scalar(k, v, self.count)
        if self.bar is not None:
            self.bar.set_postfix(loss=f"{row['loss']:.3f}", clips_s=row["clips_per_s"], wait=f"{100 * row['wait_share']:.0f}%")

    def checkpoint_due(self) -> bool:
        return bool(self.cfg.save_every) and self.count % self.cfg.save_every == 0

    def end_of_pass(self) -> None:
        _log_skipped(self)
        if not self.cfg.save_every:
            self.save()

    def state(self) -> dict[str, Any]:
        return checkpoint_state(self.count, self.optimizer, loader=self.loader, schedule=self.schedule)

    def sidecar(self) -> dict[str, Any]:
        return self.meta


def train(cfg: PretrainConfig, out: Path, resume: str = "auto", progress: bool = True) -> Path:
    """Runs pretraining; returns the path of the final weights."""
    r = _start(cfg, out, resume, progress)
    if isinstance(r, Path):  # scratch: nothing to train
        return r
    try:
        r.run()
        return _finish(r)
    except Stopped:
        if r.main_rank:  # the curves so far, beside the checkpoint the stop saved
            plot_losses(r.folder.metrics_path, r.out / "loss_curves.png")
        raise
    finally:
        r.folder.close()


def _start(cfg: PretrainConfig, out: Path, resume: str, progress: bool) -> PretrainRun | Path:
    """Builds the model, resumes it where asked, opens the data, the probes and the logs;
    returns the run, or the checkpoint of a method with nothing to train (scratch)."""
    # A bad loader setting is refused before the built-in world is generated or the data indexed
    # (the loader checks again when it is built; this costs microseconds).
    cfg.data.loader.check()
    precision = Precision.choose(cfg.device, cfg.amp, precision=cfg.precision)
    distributed = dist.init_from_env(precision.device)
    main_rank, world = dist.rank() == 0, dist.world_size()
    torch.manual_seed(cfg.seed)
    if precision.device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    graph_cfg = graph_config(cfg)
    loader: TorchClipLoader | None = None
    if graph_cfg.losses:  # scratch reads no data; otherwise the data is checked before a folder is made
        root = _data_root(cfg, progress, distributed)
        loader = _open_loader(cfg, graph_cfg, root, world, precision.device)
    commit = git_commit()
    if main_rank:
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out}: is a file; --out names a run folder (created if needed)")
        out.mkdir(parents=True, exist_ok=True)
        print(f"compass.pretrain {cfg.preset} (git {commit}, {world} process(es), {precision.device}, "
              f"{'bf16' if precision.bf16 else 'fp32'}): "
              f"{cfg.data.loader.size[1]}x{cfg.data.loader.size[0]}, width {cfg.width}, batch {cfg.data.loader.batch_size}, "
              f"objectives {', '.join(graph_cfg.losses) or 'none'}; every setting in {out / 'config.json'}")
    model = fast_layout(MultimodalGraph(graph_cfg).to(precision.device), precision.device, cfg.layout)
    folder = RunFolder(out, "step", asdict(cfg), runtime_settings(cfg), cfg.keep_last, writer=main_rank,
                       log=print if main_rank else (lambda _: None), normalise=lambda d: asdict(PretrainConfig.from_dict(d)))
    # The commit that trained it: a reused work folder may hold checkpoints of older builds.
    meta = {"preset": cfg.preset, "graph": asdict(graph_cfg), "modalities": list(graph_cfg.modalities), "git": commit}
    if loader is None:  # scratch: a random initialisation is the whole method
        folder.begin(0, fresh=True, extra={"graph": asdict(graph_cfg)})
        path = folder.save(0, model, meta, {"step": 0}) or folder.weights(0)
        folder.close()
        if main_rank:
            print(f"final checkpoint: {path}")
        return path
    r = _resume_or_begin(cfg, out, resume, precision, model, graph_cfg, folder, loader, meta, distributed)
    if main_rank and cfg.probe_every and r.count < r.total:
        _start_probe(r, graph_cfg, root)
    if main_rank:
        r.writer = _tensorboard(out, say=progress)
    r.bar = folder.progress(r.total, r.count, "pretrain", progress)
    model.train()
    return r


def _resume_or_begin(cfg: PretrainConfig, out: Path, resume: str, precision: Precision, model: MultimodalGraph,
                     graph_cfg: GraphConfig, folder: RunFolder, loader: TorchClipLoader, meta: dict[str, Any],
                     distributed: bool) -> PretrainRun:
    """The optimiser, the checkpoint resumed (or ``--init``'s weights), the folder taken and the
    schedule: the run, ready to train."""
    main_rank, world = dist.rank() == 0, dist.world_size()
    optimizer = make_optimizer(model, cfg.optim.lr, cfg.optim.weight_decay)
    schedule = {"steps_per_epoch": len(loader), "world_size": world, "batch_size": cfg.data.loader.batch_size}
    state = resume_run(folder, parse_resume(resume), model, optimizer, loader, graph_cfg, schedule)
    step = int(state["step"]) if state is not None else 0
    if state is not None and main_rank:
        print(f"resumed from step {step} ({folder.checkpoints})")
    elif cfg.init is not None:
        load_into(model, cfg.init, "--init weights")
        if main_rank:
            print(f"initialised from {cfg.init}")
    # Only once the run is known to start (a refused resume leaves the folder as it was).
    folder.begin(step, fresh=parse_resume(resume) == "none", extra={"graph": asdict(graph_cfg)})
    net: torch.nn.Module = model
    if distributed:
        net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    if cfg.compile:
        net = torch.compile(net, backend=cfg.compile_backend)  # type: ignore[assignment]
    o = cfg.optim
    plan = Schedule.of(o.epochs, o.epoch_unit, len(loader), len(loader.dataset), cfg.data.loader.batch_size, world,
                       o.max_steps, o.lr_milestones, o.lr_gamma)
    if main_rank:
        print(f"schedule: {plan.describe(o.epochs, o.epoch_unit)}")
    if main_rank and cfg.data.loader.on_error == "skip":
        _log_left_out(loader.dataset.skipped, out)
    if step >= plan.total and main_rank:
        print(f"nothing to train: the run is at step {step} of {plan.total} (pass a larger --max-steps to go on, or "
              "--resume none to start afresh)")
    return PretrainRun(cfg, out, precision, model, net, optimizer, loader, folder, meta, schedule, plan, step)


def _log_left_out(left_out: list[tuple[str, str]], out: Path) -> None:
    """Names in OUT/skipped.log the whole trajectories the index could not read (``--on-error skip``)."""
    if not left_out:
        return
    with (out / "skipped.log").open("a") as f:
        f.writelines(f"trajectory {name}: {why}\n" for name, why in left_out)
    print(f"--on-error skip: left out {len(left_out)} trajectory(ies) the index could not read; each is named in "
          f"{out / 'skipped.log'}")


def _open_loader(cfg: PretrainConfig, graph_cfg: GraphConfig, root: str, world: int,
                 device: torch.device) -> TorchClipLoader:
    """The run's loader, once the data is known to hold (or derive) every stream the graph trains on.

    Raises:
        ValueError: No trajectory has them all; the message names what is missing and the remedies.
    """
    dataset = open_dataset(root, on_error=cfg.data.loader.on_error)
    need = graph_cfg.modalities
    source = cfg.data.loader.flow_source
    have = [available_streams(t, source) for t in dataset.trajectories()]
    if have and not any(set(need) <= h for h in have):
        missing = sorted({m for h in have for m in need if m not in h})
        raise ValueError(
            f"--data {root}: no trajectory has every stream that preset {cfg.preset!r} trains on ({', '.join(need)}): "
            f"{', '.join(missing)} missing (in {sum(1 for h in have if not set(need) <= h)} of {len(have)} "
            f"trajectories); {_remedies(missing, dataset.trajectories(), source, root)}choose a preset whose streams "
            "the data has (rgb and cpc need RGB alone), or name the streams it has with --spatial and --temporal")
    settings = replace(cfg.data.loader, modalities=need, seed=cfg.seed, rank=dist.rank(), world_size=world)
    return TorchClipLoader(dataset, settings, device=device, pin_memory=device.type == "cuda")


def _remedies(missing: list[str], trajectories: list[dict[str, Any]], flow_source: str, root: str) -> str:
    """How to get the missing flow, when flow is what is missing."""
    if "flow" not in missing:
        return ""
    if flow_source == "files" and any(t["derivable"] for t in trajectories):
        return "derive flow from the data's depth and poses with --flow-source auto, or "
    return (f"write flow with python -m compass.data.flow {root} --method dis (from the images; depth and poses give "
            "exact flow), or ")


def _data_root(cfg: PretrainConfig, progress: bool, distributed: bool) -> str:
    """The dataset's root: the configured one, or the built-in world (rank 0 generates it once,
    the other ranks wait for it)."""
    if cfg.data.root is not None:
        return cfg.data.root

    main_rank = dist.rank() == 0
    root = str(default_dataset(progress=progress)) if main_rank else ""
    if distributed:
        torch.distributed.barrier()
    return root or str(default_dataset(progress=False))


def _start_probe(r: PretrainRun, graph_cfg: GraphConfig, root: str) -> None:
    """Prepares the online downstream probes and their references (the constant predictor, and
    the untrained model of this seed, built without touching the run's RNG)."""
    t_probe = time.perf_counter()
    r.probe = build_probe(graph_cfg.modalities, root, r.cfg.data.loader.size, r.cfg.data.loader.flow_scale,
                          flow_source=r.cfg.data.loader.flow_source)
    if r.probe is None:
        return
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(r.cfg.seed)
        untrained = MultimodalGraph(graph_cfg).to(r.precision.device)
        r.probe_refs = {**r.probe.constants, **r.probe.random_reference(untrained, r.precision.device)}
        del untrained
    print(f"downstream probes every {r.cfg.probe_every} steps: {', '.join(s.name for s in r.probe.sets)} "
          f"(prepared in {time.perf_counter() - t_probe:.1f} s; references: "
          + ", ".join(f"{k} {v:.4f}" for k, v in r.probe_refs.items()) + ")")


def _tensorboard(out: Path, say: bool = True) -> Any:
    """A TensorBoard writer in ``OUT/tensorboard``, or None where tensorboard is not installed
    (which `say` prints)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        if say:
            print("no TensorBoard logs (pip install tensorboard to have them in OUT/tensorboard); metrics.csv has every "
                  "figure")
        return None
    return SummaryWriter(str(out / "tensorboard"))


def _log_skipped(r: PretrainRun) -> None:
    """Appends what ``--on-error skip`` left out since the last call to ``OUT/skipped.log`` (one
    line per broken clip, naming the file and the reason) and says how many on the console."""
    if not r.main_rank or r.cfg.data.loader.on_error != "skip":
        return
    errors = list(r.loader.stats().get("errors", []))
    new = errors[r.skipped_logged:]
    if not new:
        return
    with (r.out / "skipped.log").open("a") as f:
        f.writelines(f"epoch {r.loader.epoch} step {r.count}: {message}\n" for message in new)
    r.skipped_logged = len(errors)
    print(f"--on-error skip: left out {len(errors)} broken clip(s) so far; each is named in {r.out / 'skipped.log'}")


def _finish(r: PretrainRun) -> Path:
    """Closes the logs, plots the losses; returns the final checkpoint's path."""
    if r.writer is not None:
        r.writer.close()
    _log_skipped(r)
    # A digest of the final weights: two runs (or ranks) agree bit for bit exactly when these do.
    print(f"rank {dist.rank()} weights digest {weights_digest(r.model)} (equal digests: bit-identical weights)", flush=True)
    if not r.main_rank:
        return r.folder.weights(r.count)
    plot_losses(r.folder.metrics_path, r.out / "loss_curves.png")
    prepared = r.cfg.data.loader.prepared_dir
    if prepared:  # whether the folder served this run, or was filled with other settings than its own
        stats = r.loader.stats()
        print(prepared_summary(prepared, {k.removeprefix("prepared_"): int(v) for k, v in stats.items()
                                 if k.startswith("prepared_")}))
    final = r.last_path or r.folder.weights(r.count)
    print(f"final checkpoint: {final}")
    return final


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = base_config(args)
    except (OSError, ValueError, TypeError) as e:
        return fail("compass.pretrain", ValueError(f"--config {args.config}: {e}"))
    try:
        cfg = with_flags(cfg, args)
    except ValueError as e:
        return fail("compass.pretrain", e)
    if cfg.data.root is not None and not Path(cfg.data.root).exists():
        return fail("compass.pretrain", FileNotFoundError(f"--data {cfg.data.root}: no such folder"))
    try:
        train(cfg, args.out, resume=args.resume, progress=not args.quiet)
    except Stopped as e:
        print(f"compass.pretrain: {e}", file=sys.stderr)
        return 128 + int(getattr(signal, str(e).split(":")[0], signal.SIGTERM))
    except (ValueError, LoaderError, OSError) as e:
        return fail("compass.pretrain", e)
    return 0


if __name__ == "__main__":
    sys.exit(main())
