"""The one training loop of the package: pretraining, task fine-tuning and visual odometry are
each a :class:`Loop` that says how to train on one unit of work (a batch, or an epoch) and what
to score; the loop itself counts, logs the metrics rows, checkpoints, keeps the checkpoint chosen
on validation with its ``best.json``, shows progress and stops cleanly on a signal.

The whole of it is :meth:`Loop.run`::

    while count < total:
        for item in one pass of work (an epoch of batches, or one epoch):
            train on it; count += 1
            score it where due; log the row
            checkpoint where due (and when a signal came)
            stop where a signal came (with how to resume), or at the total

A run that resumes sets :attr:`Loop.count` to its checkpoint's count before :meth:`Loop.run`.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from torch import nn

from compass.runs import RunFolder
from compass.training import GracefulStop, Stopped

__all__ = ["Loop"]


class Loop:
    """One run's training loop; a subclass fills in the work.

    Attributes:
        folder: The run folder: checkpoints, metrics.csv, best.json.
        model: What a checkpoint holds the weights of.
        count: Units (steps or epochs, the folder's unit) done so far.
        total: Units the run trains to.
        metric: The validation score (a metrics column, lower is better) that picks the
            checkpoint ``best.json`` names and retention keeps; None: no choice (pretraining).
        rows: The metrics rows so far where there is a `metric` (a resumed run starts with the
            rows of the epochs before it).
        bar: The progress bar, or None.
    """

    def __init__(self, folder: RunFolder, model: nn.Module, count: int, total: int, metric: str | None = None,
                 rows: list[dict[str, Any]] | None = None, bar: Any = None) -> None:
        self.folder, self.model, self.count, self.total = folder, model, count, total
        self.metric, self.rows, self.bar = metric, list(rows or []), bar
        self.last_path: Any = None
        self.stop: GracefulStop | None = None

    # ---------------------------------------------------------------- the work (subclasses)

    def items(self) -> Iterable[Any]:
        """One pass of work: the batches of the loader's next epoch, or a single epoch."""
        raise NotImplementedError

    def train(self, item: Any) -> dict[str, Any] | None:
        """Trains on `item`; returns its metrics (the row's training columns), or None where
        it trained nothing (a batch whose clips were all skipped as broken) and is not counted."""
        raise NotImplementedError

    def checkpoint_due(self) -> bool:
        """Whether a checkpoint falls on :attr:`count` (the last unit always has one)."""
        return False

    def score(self, row: dict[str, Any], due: bool) -> dict[str, Any] | None:
        """The metrics row of :attr:`count`: `row` (the training metrics) with whatever is scored
        here (validation where `due`, the probes on their steps); None logs no row."""
        return row

    def state(self) -> dict[str, Any]:
        """The training state a checkpoint keeps besides the weights (``training.checkpoint_state``)."""
        raise NotImplementedError

    def sidecar(self) -> dict[str, Any]:
        """What a checkpoint's sidecar records besides the run's settings."""
        return {}

    def end_of_pass(self) -> None:
        """Called after a pass that did not reach the total."""

    def report(self, row: dict[str, Any]) -> None:
        """Shows a logged row (the bar's postfix by default)."""
        if self.bar is not None:
            self.bar.set_postfix({k: f"{v:.3f}" for k, v in row.items() if k.startswith("loss") and v != ""})

    # ---------------------------------------------------------------- the loop

    def run(self) -> None:
        """Trains from :attr:`count` to :attr:`total`.

        Raises:
            Stopped: A signal asked the run to stop; the checkpoint is written and the message
                says how to continue.
            ValueError: A pass of work trained nothing (every batch of an epoch was skipped).
        """
        unit = self.folder.unit
        with GracefulStop() as self.stop:
            while self.count < self.total:
                trained = False
                for item in self.items():
                    values = self.train(item)
                    if values is None:
                        continue
                    trained, self.count = True, self.count + 1
                    if self.bar is not None:
                        self.bar.update(1)
                    due = self.count >= self.total or self.checkpoint_due()
                    row = self.score({unit: self.count, **values}, due)
                    if row is not None:
                        self._log(row)
                    if due or self.stop.signal:
                        self.save()
                    if self.stop.signal and self.count < self.total:
                        self._close_bar()
                        raise Stopped(f"{self.stop.signal}: stopped after {unit} {self.count} of {self.total}, "
                                      f"checkpoint {self.last_path or self.folder.weights(self.count)}; run the same "
                                      "command again to continue (--resume auto)")
                    if self.count >= self.total:
                        break
                else:
                    if not trained:
                        raise ValueError(f"{self.folder.out}: an epoch gave nothing to train on (every batch was "
                                         "skipped); check the data with python -m compass.data.verify")
                    self.end_of_pass()
        self._close_bar()

    def best(self) -> tuple[int, float] | None:
        """The count with the lowest :attr:`metric` so far, and that value (None before any)."""
        if self.metric is None:
            return None
        scored = [(int(r[self.folder.unit]), float(r[self.metric])) for r in self.rows
                  if r.get(self.metric) not in (None, "")]
        return min(scored, key=lambda s: s[1]) if scored else None

    def save(self) -> None:
        """A checkpoint of :attr:`count`; the best so far is kept too and named in ``best.json``."""
        best = self.best()
        path = self.folder.save(self.count, self.model, self.sidecar(), self.state(), keep=(best[0],) if best else ())
        self.last_path = path or self.last_path
        if best is not None and self.folder.writer:
            self.folder.write_best(best[0], str(self.metric), best[1])

    def _log(self, row: dict[str, Any]) -> None:
        self.folder.log_metrics(row)
        if self.metric is not None:
            self.rows.append(row)
        self.report(row)

    def _close_bar(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
