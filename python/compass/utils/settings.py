"""What every run's settings share, which a resumed run may change, and their command-line flags.

A setting marked with :func:`runtime` says where and how fast a run computes, how long it goes
on or what it keeps (device, threads, epochs, checkpoints kept); every other setting shapes the
model, the data or the schedule, and a checkpoint resumes only under the same value.
:func:`runtime_settings` reads the marks, so that the list is written once, beside each field.

A setting declared with :func:`setting` carries its command-line flag and the flag's help;
:func:`add_setting_flags` builds the flags of a config (nested configs included) from them and
:func:`given_settings` reads back the ones given, as dotted names that :func:`with_settings`
applies. A flag left out keeps the value of the config it overrides.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field, fields, is_dataclass, replace
from typing import Any

from compass.utils.cli import nonneg_int

__all__ = ["FinetuneSettings", "RunSettings", "add_setting_flags", "given_settings", "runtime", "runtime_settings", "setting",
           "with_settings"]

_RUNTIME = "runtime"
_FLAG = "flag"


def runtime(default: Any) -> Any:
    """A dataclass field with `default` that a resumed run may change."""
    return field(default=default, metadata={_RUNTIME: True})


@dataclass(frozen=True)
class Flag:
    """A setting's command-line flag.

    Attributes:
        name: The flag (``--batch-size``).
        help: What ``--help`` says of it.
        type: Parses the flag's text (argparse's ``type``: a bad value is an error naming the flag).
        choices: The values allowed.
        convert: Turns the parsed value into the setting's (megabytes into bytes, a path into an
            absolute one).
        switch: The value a flag without an argument sets (``--compile``, ``--no-amp``).
    """

    name: str
    help: str
    type: Callable[[str], Any] | None = None
    choices: tuple[Any, ...] | None = None
    convert: Callable[[Any], Any] | None = None
    switch: Any = None


def setting(default: Any = MISSING, *, flag: str, help: str, type: Callable[[str], Any] | None = None,
            choices: tuple[Any, ...] | None = None, convert: Callable[[Any], Any] | None = None, switch: Any = None,
            is_runtime: bool = False, default_factory: Any = MISSING) -> Any:
    """A dataclass field with its command-line flag (and, with `is_runtime`, a resumed run may
    change it)."""
    metadata = {_FLAG: Flag(flag, help, type, choices, convert, switch), _RUNTIME: is_runtime}
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=metadata)
    return field(default=default, metadata=metadata)


def _flags(config: Any) -> list[tuple[str, Flag]]:
    return [(name, f.metadata[_FLAG]) for name, f in _settings(config) if f.metadata.get(_FLAG) is not None]


def add_setting_flags(parser: argparse.ArgumentParser, config: Any, only: tuple[str, ...] | None = None) -> list[str]:
    """Adds the flag of every setting of `config` (a dataclass or its class, nested ones
    included) that declares one, or of those named in `only` (dotted, in that order); returns
    the settings' dotted names (each flag's destination in the parsed arguments)."""
    declared = dict(_flags(config))
    names = list(declared) if only is None else list(only)
    for name in names:
        flag = declared[name]
        if flag.switch is not None:
            parser.add_argument(flag.name, dest=name, action="store_const", const=flag.switch, default=None, help=flag.help)
            continue
        kwargs: dict[str, Any] = {"type": flag.type} if flag.type is not None else {}
        metavar = None if flag.choices else flag.name.lstrip("-").upper().replace("-", "_")
        parser.add_argument(flag.name, dest=name, default=None, choices=flag.choices, metavar=metavar, help=flag.help, **kwargs)
    return names


def given_settings(args: argparse.Namespace, config: Any, names: list[str]) -> dict[str, Any]:
    """The settings among `names` whose flags were given, by dotted name, their values converted."""
    declared = dict(_flags(config))
    given = {}
    for name in names:
        value = getattr(args, name, None)
        if value is not None:
            convert = declared[name].convert
            given[name] = convert(value) if convert is not None else value
    return given


def with_settings(config: Any, values: dict[str, Any]) -> Any:
    """`config` with the settings `values` names (dotted: ``data.loader.batch_size``) replaced.

    Raises:
        ValueError: A value the settings refuse (the dataclass's own checks).
    """
    top: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for name, value in values.items():
        head, _, rest = name.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            top[head] = value
    for head, inner in nested.items():
        top[head] = with_settings(getattr(config, head), inner)
    return replace(config, **top)


def _settings(config: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """Every leaf setting of `config` (a dataclass or its class) as (dotted name, field), the
    fields of nested dataclasses (``data.loader.num_threads``) in place of the dataclass."""
    out: list[tuple[str, Any]] = []
    for f in fields(config):
        value = getattr(config, f.name, None) if not isinstance(config, type) else _default(f)
        if is_dataclass(value) and not f.metadata:
            out += _settings(value, f"{prefix}{f.name}.")
        else:
            out.append((prefix + f.name, f))
    return out


def runtime_settings(config: Any) -> tuple[str, ...]:
    """The dotted names of the settings of `config` (a dataclass or its class) marked
    :func:`runtime`, nested dataclasses' included (``data.loader.num_threads``)."""
    return tuple(name for name, f in _settings(config) if f.metadata.get(_RUNTIME))


def _default(f: Any) -> Any:
    return f.default_factory() if f.default_factory is not MISSING else f.default


@dataclass(frozen=True, kw_only=True)
class RunSettings:
    """The settings of every run: pretraining, fine-tuning and visual odometry.

    Attributes:
        seed: Seed of initialisation, sampling and augmentation.
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
        amp: bfloat16 autocast where it pays (CUDA; see ``training.Precision``).
        keep_last: Checkpoints kept, the newest (0: all); a run chosen on validation keeps the
            chosen one too.
    """

    seed: int = setting(0, flag="--seed", type=nonneg_int, help="seed of initialisation, sampling and augmentation")
    device: str = setting("auto", flag="--device", choices=("auto", "cpu", "cuda"), is_runtime=True,
                          help="auto picks CUDA when available")
    amp: bool = setting(True, flag="--no-amp", switch=False, is_runtime=True, help="no bfloat16 autocast (as --precision fp32)")
    keep_last: int = setting(3, flag="--keep-last", type=nonneg_int, is_runtime=True,
                             help="checkpoints kept, the newest (default 3; 0: all)")


@dataclass(frozen=True, kw_only=True)
class FinetuneSettings(RunSettings):
    """The settings a fine-tuning run (a regression task, or visual odometry) adds.

    Attributes:
        checkpoint: Starting weights (a pretraining checkpoint, a fine-tuned model, a run
            folder, or a reference ``.pth.tar``); None trains from scratch.
        freeze: Train the head only.
        width: Encoder width from scratch (a checkpoint brings its own).
        batch_size: Clips per batch.
        threads: Loader threads decoding frames (0: every available core).
    """

    checkpoint: str | None = None
    freeze: bool = False
    width: float = 0.25
    batch_size: int = 16
    threads: int = runtime(0)
