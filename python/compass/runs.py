"""A training run's folder, one implementation for pretraining, fine-tuning and visual odometry.

``OUT/config.json`` (the run's settings, written once the run is known to start, atomically),
``OUT/metrics.csv`` (one row per step or epoch, appended under the columns the file already
has), ``OUT/checkpoints/`` (named by what the run counts: ``step_N`` or ``epoch_N``, see
:mod:`compass.checkpoint`), a progress bar, and the resume policy:

- ``resume="auto"`` continues from the newest readable checkpoint, and only when the settings
  that shape the model, the data and the schedule are those the checkpoint was trained with;
  otherwise a ``ValueError`` names each setting that differs. Settings a run may change when it
  resumes (where and how fast it runs, how long it goes on) are the task's ``runtime`` names.
- ``resume="none"`` starts afresh: the old run's checkpoints are removed once this one starts.
- a number resumes that checkpoint (with the same check).

One writer per folder: :meth:`RunFolder.begin` takes an advisory lock on ``OUT/.lock`` (held
until the run's process exits or :meth:`RunFolder.close`; the kernel drops it when the holder
dies, so a stale lock never blocks), and a second run on the same folder is refused with the
holder's PID before it writes anything.

Each task supplies its model, data, step and the names above; this module holds the rest.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from compass import checkpoint as ckpt
from compass.training import progress
from compass.utils.files import read_csv_numbers, write_json_atomic

__all__ = ["RunFolder", "differing_settings", "flatten_settings", "parse_resume"]


def flatten_settings(value: Any, prefix: str = "") -> dict[str, Any]:
    """Nested settings as ``{"data.loader.size": [64, 64], ...}``, with tuples as lists (as a
    JSON sidecar holds them)."""
    value = json.loads(json.dumps(value, default=str))
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out |= flatten_settings(v, f"{prefix}{k}.") if isinstance(v, dict) and v else {f"{prefix}{k}": v}
        return out
    return {prefix.rstrip("."): value}


def differing_settings(recorded: dict[str, Any], ours: dict[str, Any], runtime: Iterable[str] = ()) -> list[str]:
    """The settings (dotted names) whose values differ between `recorded` and `ours`, as
    ``"name: A there, B here"``; a `runtime` name (or a prefix of names, ``data.loader.prefetch``
    or ``optim.epochs``) is left out."""
    held, now = flatten_settings(recorded), flatten_settings(ours)
    skip = tuple(runtime)

    def ignored(name: str) -> bool:
        return any(name == r or name.startswith(r + ".") for r in skip)

    missing = object()
    return [f"{k}: {held.get(k, 'absent')!r} there, {now.get(k, 'absent')!r} here"
            for k in sorted(set(held) | set(now))
            if not ignored(k) and held.get(k, missing) != now.get(k, missing)]


def parse_resume(value: str | int | bool | None) -> str | int:
    """``auto``, ``none`` or a checkpoint number, from a flag or a call (True is ``auto``,
    False is ``none``).

    Raises:
        ValueError: Anything else.
    """
    if value is True or value is None:
        return "auto"
    if value is False:
        return "none"
    if isinstance(value, int):
        return value
    text = str(value).strip().lower()
    if text in ("auto", "none"):
        return text
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"--resume must be auto, none or a checkpoint number, got {value!r}") from None


@dataclass
class RunFolder:
    """The folder `out` of one run.

    Args:
        unit: What the run counts and names its checkpoints by: ``step`` or ``epoch``.
        settings: The settings that config.json records and that a checkpoint must share to be
            resumed (each checkpoint's sidecar holds them under ``config``).
        runtime: Names (dotted) of the settings a resumed run may change.
        keep_last: Checkpoints kept, the newest (0: all); :meth:`save` may keep others too.
        writer: Whether this process writes (rank 0 of a distributed run).
        log: Where messages go.
        normalise: Reads a checkpoint's recorded settings into today's form (an older release's
            layout) before they are compared.
    """

    out: Path
    unit: str
    settings: dict[str, Any]
    runtime: tuple[str, ...] = ()
    keep_last: int = 0
    writer: bool = True
    log: Callable[[str], None] = print
    normalise: Callable[[dict[str, Any]], dict[str, Any]] | None = None
    _fields: list[str] | None = field(default=None, init=False, repr=False)
    _lock: Any = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.out.exists() and not self.out.is_dir():  # before anything reads or writes there
            raise ValueError(f"--out {self.out}: is a file; --out names a run folder (created if needed)")

    def lock(self) -> None:
        """Takes the folder's writer lock (idempotent).

        Raises:
            ValueError: Another live process holds it; the message names its PID.
        """
        if self._lock is not None or not self.writer:
            return
        import fcntl
        import os

        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / ".lock"
        handle = path.open("a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            handle.close()
            raise ValueError(f"{self.out}: another run (PID {holder}) is writing this folder; wait for it to end, or "
                             "pass another --out") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        self._lock = handle

    def close(self) -> None:
        """Releases the writer lock (the process's exit does too)."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def __del__(self) -> None:
        self.close()

    @property
    def checkpoints(self) -> Path:
        return self.out / "checkpoints"

    @property
    def metrics_path(self) -> Path:
        return self.out / "metrics.csv"

    def weights(self, count: int) -> Path:
        """The weights file of checkpoint `count`."""
        return ckpt.weights_path(self.checkpoints, count, self.unit)

    def write_best(self, count: int, metric: str, value: float) -> None:
        """Records checkpoint `count` as the one chosen on validation by `metric` (its `value`) in
        ``best.json``: ``{UNIT: count, "metric", "value", "weights"}``, the one schema a fine-tuning
        or VO run folder has, which :func:`compass.checkpoint.resolve_checkpoint` reads."""
        write_json_atomic(self.out / "best.json", {self.unit: int(count), "metric": metric, "value": float(value),
                                                   "weights": str(self.weights(count).relative_to(self.out))})

    # ------------------------------------------------------------------ resume

    def sidecar(self, count: int) -> dict[str, Any]:
        """The sidecar of checkpoint `count`.

        Raises:
            CheckpointError: It is missing or cannot be read (``auto`` skips such a checkpoint).
        """
        weights = self.weights(count)
        recorded = ckpt.read_sidecar(weights)
        if recorded is None:
            raise ckpt.CheckpointError(f"{weights.with_suffix('.json')}: no sidecar beside the weights")
        return recorded

    def check_settings(self, count: int, hint: str = "") -> None:
        """Refuses checkpoint `count` when it was trained with other settings.

        Raises:
            ValueError: Settings differ; the message names each.
            CheckpointError: Its sidecar is missing or cannot be read, or its settings cannot
                (``auto`` skips it).
        """
        weights = self.weights(count)
        held = self.sidecar(count).get("config", {})
        # Settings that cannot be read are a damaged sidecar, not another run: CheckpointError, so
        # that ``auto`` falls back to the checkpoint before it.
        if not isinstance(held, dict):
            raise ckpt.CheckpointError(f"{weights.with_suffix('.json')}: its settings are a {type(held).__name__}, not an "
                                       "object (a damaged sidecar)")
        if self.normalise is not None:
            try:
                held = self.normalise(held)
            except (TypeError, ValueError, AttributeError, KeyError) as e:
                raise ckpt.CheckpointError(f"{weights.with_suffix('.json')}: cannot read the settings it was trained "
                                           f"with ({e}; a damaged sidecar)") from e
        differ = differing_settings(held, self.settings, self.runtime)
        if differ:
            raise ValueError(f"{weights.with_suffix('.json')}: {self.out} holds another run ({'; '.join(differ)}); "
                             + (hint or "pass the same settings, another --out, or --resume none to start afresh there"))

    def resume(self, mode: str | int | bool | None, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
               loader: Any = None, check: Callable[[int, dict[str, Any]], None] | None = None,
               after: Callable[[int, dict[str, Any]], None] | None = None, hint: str = "") -> dict[str, Any] | None:
        """Restores the checkpoint `mode` names and returns its training state, or None (a
        fresh start). `check(count, state)` may refuse it first, with a message more specific
        than the settings' (e.g. another graph); then the settings are checked; then
        `after(count, state)` (e.g. another schedule). Nothing is written here: see :meth:`begin`.

        Raises:
            ValueError: The checkpoint holds another run, or `mode` is not auto, none or a number.
        """
        mode = parse_resume(mode)

        def every(count: int, state: dict[str, Any]) -> None:
            if check is not None:
                check(count, state)
            self.check_settings(count, hint)
            if after is not None:
                after(count, state)

        if mode == "none":
            return None
        if mode == "auto":
            return ckpt.resume_latest(self.checkpoints, model, optimizer, loader, log=self.log, check=every, unit=self.unit)
        return ckpt.restore(self.checkpoints, int(mode), model, optimizer, loader, every, unit=self.unit)

    def begin(self, start: int, fresh: bool, extra: dict[str, Any] | None = None) -> None:
        """Takes the folder for this run once it is known to start (a refused resume leaves it
        as it was): removes an old run's checkpoints when starting `fresh`, drops the metrics
        rows after `start` (they are trained, and logged, again), writes config.json (the
        settings and `extra`)."""
        if not self.writer:
            return
        self.lock()
        if fresh:
            dropped = ckpt.prune_checkpoints(self.checkpoints, 0, drop_all=True, unit=self.unit)
            if dropped:
                self.log(f"--resume none: removed the {len(dropped)} checkpoint(s) of the run that was in {self.checkpoints}")
        ckpt.cut_csv(self.metrics_path, self.unit, start)
        write_json_atomic(self.out / "config.json", {**self.settings, **(extra or {})})
        self._fields = _csv_header(self.metrics_path)

    # ------------------------------------------------------------------ during the run

    def log_metrics(self, row: dict[str, Any]) -> None:
        """Appends one row to metrics.csv (the first row's keys become the columns; a resumed
        run keeps the file's)."""
        if not self.writer:
            return
        new = self._fields is None
        self._fields = self._fields or list(row)
        with self.metrics_path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._fields, extrasaction="ignore", restval="")
            if new:
                w.writeheader()
            w.writerow(row)

    def metrics(self) -> list[dict[str, float]]:
        """The rows of metrics.csv, as numbers."""
        return read_csv_numbers(self.metrics_path)

    def save(self, count: int, model: torch.nn.Module, sidecar: dict[str, Any], state: dict[str, Any],
             keep: tuple[int, ...] = ()) -> Path | None:
        """Writes checkpoint `count` (its sidecar gets the settings as ``config``) and prunes to
        `keep_last` plus `keep`; returns the weights' path (None on a process that does not write)."""
        if not self.writer:
            return None
        path = ckpt.save_checkpoint(self.checkpoints, count, model, {"config": self.settings, **sidecar}, state, self.unit)
        ckpt.prune_checkpoints(self.checkpoints, self.keep_last, keep=keep, unit=self.unit)
        return path

    def progress(self, total: int, initial: int, desc: str, enabled: bool = True) -> Any:
        """The run's progress bar (None when disabled or on a process that does not write)."""
        return progress(total, initial, desc, self.unit, enabled and self.writer)


def _csv_header(path: Path) -> list[str] | None:
    """The columns of an existing metrics CSV (a resumed run appends under them), or None."""
    if not path.is_file():
        return None
    with path.open(newline="") as f:
        return next(csv.reader(f), None)
