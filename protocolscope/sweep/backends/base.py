"""The one interface every sweep backend implements (docs/sweeps.md, "Backends").

A backend is made for one sweep (:class:`BackendContext`: the sweep directory, the
workers, its options), then :func:`protocolscope.sweep.run_sweep` calls

1. :meth:`Backend.check_memory` with the tasks: refuse, before anything starts, tasks
   whose estimated memory does not fit where they will run;
2. :meth:`Backend.submit` with the typed tasks (:class:`~protocolscope.sweep.task.Task`);
3. :meth:`Backend.collect`, which yields each run's
   :class:`~protocolscope.sweep.task.RunResult` as it finishes (and may print progress:
   :meth:`Backend.progress` says where each task is);
4. :meth:`Backend.cancel` if the sweep stops early (Ctrl-C, an error): the tasks in flight
   are stopped (they checkpoint first where they can).

A new backend is a subclass with a ``name`` in :data:`protocolscope.sweep.backends.BACKENDS`.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from protocolscope.sweep.task import RunResult, Task

#: the states of a task that :meth:`Backend.progress` reports
STATES = ("pending", "running", "done", "failed", "requeued")


@dataclass
class BackendContext:
    """What a backend knows of its sweep.

    Attributes
    ----------
    out : Path
        The sweep directory (the driver's).
    workers : int
        Tasks at a time (the local pool's size; a cap on Ray; Slurm's array limit when
        its options give none).
    workers_given : bool
        Whether ``workers`` was given, not defaulted.
    address : str or None
        The Ray cluster (Ray only).
    options : Any
        The backend's own options record (the Slurm backend's :class:`SlurmOptions`).
    say : callable
        Prints one progress line (``sweep: ...`` on stderr, unless quiet).
    """

    out: Path
    workers: int
    workers_given: bool = False
    address: str | None = None
    options: Any = None
    say: Callable[[str], None] = field(default=lambda line: None)


class Backend(abc.ABC):
    """A place where a sweep's tasks run (module docstring)."""

    name: ClassVar[str]

    def __init__(self, context: BackendContext) -> None:
        self.context = context

    @classmethod
    def available(cls) -> None:
        """Raise a one-line :class:`~protocolscope.errors.ProtocolscopeError` when this
        backend cannot run here (a missing package), before anything is written."""
        return None

    def describe(self, n_tasks: int) -> str:
        """Where the tasks run, for the sweep's first line (``2 local workers``)."""
        return self.name

    def population_split(self) -> int:
        """Split populations while there are fewer tasks than this
        (:func:`~protocolscope.sweep.task.group_populations`): the workers by default."""
        return self.context.workers

    def check_memory(self, tasks: Sequence[Task], force: bool) -> None:
        """Refuse tasks whose runs held at once do not fit (default: no check here; each
        run checks the memory it sees when it starts)."""
        return None

    @abc.abstractmethod
    def submit(self, tasks: Sequence[Task]) -> None:
        """Hand the tasks over (they may start at once)."""

    @abc.abstractmethod
    def collect(self) -> Iterator[RunResult]:
        """Each run's result as it finishes, until every submitted task is done."""

    def progress(self) -> dict[str, str]:
        """Task name -> one of :data:`STATES`."""
        return {}

    @abc.abstractmethod
    def cancel(self) -> None:
        """Stop the tasks still in flight (the sweep stops early)."""


def task_memory(task: Task) -> int:
    """Estimated peak bytes of a task: its population's members, each one run."""
    from protocolscope.config import TrainConfig
    from protocolscope.training.memory import estimate_memory

    return estimate_memory(TrainConfig.from_dict(task.runs[0].config)).total * len(task.runs)


def memory_needs(tasks: Sequence[Task]) -> list[tuple[str, int]]:
    """(task name, estimated bytes) of each task."""
    return [(task.name, task_memory(task)) for task in tasks]
