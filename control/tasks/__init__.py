"""Simulated tasks from the paper's real-world experiments, each with a closed-loop expert."""

from __future__ import annotations

from collections.abc import Callable

from control.tasks.base import Task


def _pick() -> Task:
    from control.tasks.pick import PickTask

    return PickTask()


def _transport() -> Task:
    from control.tasks.transport import TransportTask

    return TransportTask()


def _kitchen() -> Task:
    from control.tasks.kitchen import KitchenTask

    return KitchenTask()


TASKS: dict[str, Callable[[], Task]] = {"pick": _pick, "transport": _transport,
                                        "kitchen": _kitchen}


def make_task(name: str) -> Task:
    try:
        factory = TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}") from None
    return factory()
