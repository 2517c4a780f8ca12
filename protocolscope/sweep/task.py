"""What a backend is given and what it gives back: typed tasks and results.

A :class:`Task` is what one worker (a process of the local pool, a Ray task, a Slurm
array task) trains: one run, or the runs of a sweep that differ only in their seed as
one population (:func:`group_populations`, docs/population.md).  Each run is a
:class:`RunTask`: its name, its config, its directory and the :class:`RunOptions` it
trains with.  A run's outcome is a :class:`RunResult`, the line of ``summary.csv`` it
becomes.  All of them are plain data that pickle (they travel to Ray and Slurm workers).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from protocolscope.training.runoptions import RunOptions


@dataclass(frozen=True)
class RunTask:
    """One run of a sweep as a worker trains it.

    Attributes
    ----------
    name : str
        The run's directory name under the sweep directory.
    config : dict
        Its :class:`~protocolscope.config.TrainConfig` as a dict (``to_dict``).
    out : str
        Its run directory, absolute; empty in a Ray task (set on the node).
    options : RunOptions
        How it trains.
    key : str
        The sweep's scratch key on Ray (empty elsewhere).
    """

    name: str
    config: dict[str, Any]
    out: str
    options: RunOptions = field(default_factory=RunOptions)
    key: str = ""

    def with_out(self, out: str, key: str | None = None) -> RunTask:
        return dataclasses.replace(self, out=out, key=self.key if key is None else key)


@dataclass(frozen=True)
class Task:
    """What one worker trains: one run, or several seeds of one config as a population."""

    runs: tuple[RunTask, ...]

    @property
    def name(self) -> str:
        return "+".join(run.name for run in self.runs)

    @property
    def is_population(self) -> bool:
        return len(self.runs) > 1

    @property
    def threads(self) -> int:
        return int(self.runs[0].config.get("threads", 1))


@dataclass(frozen=True)
class RunResult:
    """A run's outcome: its status, a one-line error ("" for none) and the summary of
    its ``metrics.csv`` (:func:`protocolscope.sweep.summary.metrics_summary`)."""

    name: str
    status: str
    error: str = ""
    summary: dict[str, Any] = field(default_factory=dict)


def _config_key(config: dict[str, Any]) -> str:
    return json.dumps({k: v for k, v in config.items() if k != "seed"}, sort_keys=True)


def group_populations(runs: list[Any], workers: int) -> list[Any]:
    """Runs whose configs differ only in the seed become one population task each, in
    the order of their first run; a group is split in halves while there are fewer tasks
    than ``workers`` (an idle worker is worth more than a bigger population).

    ``runs`` are :class:`RunTask`\\ s (gives :class:`Task`\\ s), or, as before the typed
    tasks, dicts with ``name`` and ``config`` (gives the dict itself for a lone run and
    ``{"name": "a+b", "members": [...]}`` for a population).
    """
    groups: dict[str, list[Any]] = {}
    for run in runs:
        config = run.config if isinstance(run, RunTask) else run["config"]
        groups.setdefault(_config_key(config), []).append(run)
    chunks = list(groups.values())
    while len(chunks) < workers and any(len(c) > 1 for c in chunks):
        big = max(range(len(chunks)), key=lambda i: len(chunks[i]))
        half = (len(chunks[big]) + 1) // 2
        chunks[big:big + 1] = [chunks[big][:half], chunks[big][half:]]
    if all(isinstance(run, RunTask) for run in runs):
        return [Task(runs=tuple(chunk)) for chunk in chunks]
    return [c[0] if len(c) == 1 else {"name": "+".join(t["name"] for t in c), "members": c}
            for c in chunks]


def single_tasks(runs: list[RunTask]) -> list[Task]:
    """One task per run (``--no-population``)."""
    return [Task(runs=(run,)) for run in runs]

