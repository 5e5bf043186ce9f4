"""The downstream regression tasks on annotated clips, by name: vehicle steering (``racing``)
and drone velocity (``drone``). Fine-tuning (:mod:`compass.finetune`) trains them and the
pretraining's online probe (:mod:`compass.probe`) reads the racing set through them; visual
odometry, trained by steps on flow, is :mod:`compass.finetune.vo`."""

from __future__ import annotations

from compass.tasks.drone import DRONE
from compass.tasks.racing import RACING
from compass.tasks.spec import RegressionTask, TrainingSettings

__all__ = ["TASKS", "TASK_NAMES", "RegressionTask", "TrainingSettings", "get_task"]

TASKS: dict[str, RegressionTask] = {task.name: task for task in (RACING, DRONE)}
TASK_NAMES = tuple(TASKS)


def get_task(name: str) -> RegressionTask:
    """The task called `name` (``racing`` or ``drone``).

    Raises:
        ValueError: An unknown name.
    """
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r} (expected one of {', '.join(TASK_NAMES)})") from None
