"""The command line of ``python -m compass.pretrain``, read from the settings: every flag that sets
a field of :class:`compass.config.PretrainConfig` (or of its data, loader and optimiser settings)
is declared beside that field, with its help (``compass.utils.settings.setting``); this module
only orders them into sections and adds what is not a setting (the method, the scale, the base
config, the run folder, resuming, quiet). A flag left out keeps the value of the scale's
settings or of ``--config``'s file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from compass.config import PRESET_CONFIGS, PretrainConfig
from compass.methods import METHODS
from compass.models.encoders import MODALITY_CHANNELS
from compass.models.graph import GRAPH_OPTION_HELP, GRAPH_OPTIONS, GRAPH_VARIANTS
from compass.utils.cli import Parser, Renamed
from compass.utils.settings import add_setting_flags, given_settings, with_settings

__all__ = ["base_config", "build_parser", "with_flags"]

# The settings with a flag, in the order --help lists them: what is trained and on what; the
# graph; how the loader reads; where and how the run computes and what it keeps.
SCHEDULE = ("init", "data.root", "optim.epochs", "optim.max_steps", "optim.epoch_unit", "optim.lr_milestones",
            "data.loader.batch_size", "data.loader.size", "data.loader.num_blocks", "width")
OBJECTIVES = ("spatial", "temporal", "objectives", "loss_weights")
DATA = ("optim.lr", "data.loader.num_threads", "data.loader.cache_bytes", "data.loader.prepared_dir",
        "data.loader.flow_source", "data.loader.start_step", "data.loader.on_error")
RUNTIME = ("seed", "device", "amp", "precision", "compile", "compile_backend", "layout", "save_every", "probe_every",
           "keep_last")
SETTINGS = (*SCHEDULE, *OBJECTIVES, *DATA, *RUNTIME)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="python -m compass.pretrain",
        description="COMPASS pretraining (or a baseline) on the built-in world or any dataset the loader reads. "
        "With no arguments: the compass preset, CPU-sized, on the built-in data (generated once, about 20 s).",
    )
    p.add_argument("--preset", default=None, choices=sorted(METHODS),
                   help="method: compass (the paper), or a baseline: cpc, cmc, joint, disjoint, rgb, scratch (default compass)")
    p.add_argument("--scale", default="cpu", choices=sorted(PRESET_CONFIGS),
                   help="base settings: cpu (small images, width 0.25, a few epochs: minutes on a laptop) or "
                   "paper (the authors' run: 128x128, full width, batch 16, 600 epochs; for GPUs)")
    p.add_argument("--preset-config", dest="scale", action=Renamed, new="--scale")
    p.add_argument("--config", type=Path, default=None,
                   help="a run's config.json to repeat it: its settings are the base, and the flags given override them "
                   "(instead of --scale)")
    p.add_argument("--out", type=Path, default=Path("runs/pretrain"),
                   help="where config.json, metrics.csv, checkpoints/ and loss_curves.png go")
    add_setting_flags(p, PretrainConfig, SCHEDULE)
    add_setting_flags(p, PretrainConfig, OBJECTIVES)
    p.add_argument("--graph-variant", default=None, choices=sorted(GRAPH_VARIANTS),
                   help="the graph's reading of the paper: paper (default: G on encoder features before F_m, every spatial "
                   "modality an L_sm anchor, instance-level L_s, terms summed, Eq. 1's other-step negatives, L_sm with "
                   "the anchor's own future, instance baselines' negatives from other clips) or legacy (compass 0.1.0 "
                   "entirely, the baselines' scoring included); the flags below change one setting each")
    for name, values in GRAPH_OPTIONS.items():
        p.add_argument(f"--{name.replace('_', '-')}", default=None, choices=values, help=GRAPH_OPTION_HELP[name])
    add_setting_flags(p, PretrainConfig, DATA)
    add_setting_flags(p, PretrainConfig, RUNTIME)
    p.add_argument("--amp-cpu", dest="precision", action=Renamed, new="--precision", const="bf16")
    p.add_argument("--resume", default="auto",
                   help="auto (default: the latest checkpoint in --out, if any, when it was trained with the same settings; "
                   "otherwise the run stops naming what differs), none (start afresh; removes the old run's checkpoints), "
                   "or a step number")
    p.add_argument("--quiet", action="store_true", help="a line at the start and the result only: no progress bar")
    return p


def base_config(args: argparse.Namespace) -> PretrainConfig:
    """The settings the flags override: a run's config.json (``--config``) or the scale's."""
    if args.config is None:
        return PRESET_CONFIGS[args.scale]
    return PretrainConfig.from_dict(json.loads(Path(args.config).read_text()))


def with_flags(cfg: PretrainConfig, args: argparse.Namespace) -> PretrainConfig:
    """`cfg` with every flag given on the command line applied (a flag left out keeps `cfg`'s value).

    Raises:
        ValueError: A value the settings refuse, or a stream no encoder exists for (the message
            names the flag).
    """
    values = given_settings(args, PretrainConfig, list(SETTINGS))
    if "optim.max_steps" in values and "optim.epochs" not in values:
        # A total, as in Lightning and timm: the preset's epoch count does not cut it short (an epoch is a step at least).
        values["optim.epochs"] = max(values["optim.max_steps"], cfg.optim.epochs)
    for flag in ("spatial", "temporal"):
        unknown = [m for m in values.get(flag, ()) if m not in MODALITY_CHANNELS]
        if unknown:  # a typo is not a stream the data lacks
            raise ValueError(f"--{flag}: unknown stream(s) {', '.join(unknown)} (known: {', '.join(MODALITY_CHANNELS)})")
    for name in ("preset", "graph_variant"):
        if getattr(args, name) is not None:
            values[name] = getattr(args, name)
    options = {name: getattr(args, name) for name in GRAPH_OPTIONS if getattr(args, name) is not None}
    if options:
        values["graph_options"] = options
    result: PretrainConfig = with_settings(cfg, values)
    return result
