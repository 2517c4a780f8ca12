"""The Slurm backend's options (:class:`SlurmOptions`): CLI flags or a spec's ``[slurm]``
table.  Apart from :mod:`protocolscope.sweep.backends.slurm` so that reading a spec
checks its table without importing the backends."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from protocolscope.errors import ProtocolscopeError, require

if TYPE_CHECKING:
    from protocolscope.sweep.task import Task


def parse_time(text: str | int) -> int:
    """Minutes of a Slurm time limit: ``90``, ``1:30:00``, ``45:00``, ``2-00:00:00``."""
    raw = str(text).strip()
    match = re.fullmatch(r"(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?", raw)
    require(match is not None and raw != "",
            f"time must be minutes or [D-]HH:MM:SS such as 90 or 1:30:00, got {text!r}")
    days, a, b, c = match.groups()
    if b is None:  # minutes, or D-HH
        minutes = int(a) * (60 if days else 1)
    elif c is None:  # MM:SS, or D-HH:MM
        minutes = int(a) * 60 + int(b) if days else int(a) + (int(b) > 0)
    else:  # HH:MM:SS
        minutes = int(a) * 60 + int(b) + (int(c) > 0)
    minutes += int(days or 0) * 24 * 60
    require(minutes > 0, f"time must be at least a minute, got {text!r}")
    return minutes


def _sbatch_pairs(args: Sequence[str]) -> dict[str, Any]:
    """``["--qos=high", "--exclusive"]`` as submitit's ``additional_parameters``."""
    pairs: dict[str, Any] = {}
    for arg in args:
        require(isinstance(arg, str) and arg.startswith("--") and len(arg) > 2,
                f"an extra sbatch argument is --name=value or --flag, got {arg!r}")
        key, sep, value = arg[2:].partition("=")
        pairs[key.replace("-", "_")] = value if sep else True
    return pairs


@dataclass(frozen=True)
class SlurmOptions:
    """The Slurm backend's options: CLI flags, or the spec's ``[slurm]`` table (flags
    given on the command line win).

    Attributes
    ----------
    partition : str or None
        ``--partition`` (None: the cluster's default).
    time : str
        The time limit of a task, minutes or ``[D-]HH:MM:SS``; a task that reaches it is
        requeued from its checkpoint.
    cpus_per_task : int or None
        CPUs of a task (None: the runs' ``threads``).
    mem : str or None
        Memory of a task (``4G``, ``500M``; None: the cluster's default); each task
        checks its runs' estimates against it before it submits.
    array_parallelism : int or None
        Tasks of the array running at once (``--array=0-N%K``; None: ``--workers`` if
        given, else all).
    sbatch_args : tuple of str
        Extra ``sbatch`` arguments, ``--name=value`` or ``--flag``.
    signal_delay_s : int
        Seconds before the time limit at which a task is asked to checkpoint and requeue.
    wait : bool
        Wait for every task and write the final summary (False: submit, write a summary
        of pending runs, return; rerun the sweep to collect).
    """

    partition: str | None = None
    time: str = "60"
    cpus_per_task: int | None = None
    mem: str | None = None
    array_parallelism: int | None = None
    sbatch_args: tuple[str, ...] = ()
    signal_delay_s: int = 90
    wait: bool = True

    def __post_init__(self) -> None:
        require(self.partition is None or (isinstance(self.partition, str) and self.partition),
                f"partition must be a name, got {self.partition!r}")
        parse_time(self.time)
        for name in ("cpus_per_task", "array_parallelism"):
            value = getattr(self, name)
            require(value is None or (isinstance(value, int) and not isinstance(value, bool)
                                      and value > 0),
                    f"{name} must be a positive integer, got {value!r}")
        if self.mem is not None:
            from protocolscope.training.memory import parse_mem

            parse_mem(self.mem)
        require(isinstance(self.signal_delay_s, int) and self.signal_delay_s > 0,
                f"signal_delay_s must be a positive integer, got {self.signal_delay_s!r}")
        _sbatch_pairs(self.sbatch_args)

    @classmethod
    def from_table(cls, table: dict[str, Any], source: str = "<spec>") -> SlurmOptions:
        """The options of a spec's ``[slurm]`` table (one line per bad key or value)."""
        names = [f.name for f in dataclasses.fields(cls)]
        for key in table:
            require(key in names, f"{source}: unknown key {key!r} in [slurm] (one of "
                                  f"{', '.join(names)})")
        values = dict(table)
        if "time" in values:
            values["time"] = str(values["time"])
        if "mem" in values:
            values["mem"] = str(values["mem"])
        if "sbatch_args" in values:
            require(isinstance(values["sbatch_args"], list),
                    f"{source}: [slurm] sbatch_args must be a list of strings")
            values["sbatch_args"] = tuple(values["sbatch_args"])
        try:
            return cls(**values)
        except ProtocolscopeError as err:
            raise ProtocolscopeError(f"{source}: [slurm] {err}") from None

    def merged(self, flags: dict[str, Any]) -> SlurmOptions:
        """These options with the given flags (not None) on top."""
        given = {k: v for k, v in flags.items() if v is not None}
        return dataclasses.replace(self, **given)

    def executor_parameters(self, task: Task, workers: int | None) -> dict[str, Any]:
        """submitit's ``SlurmExecutor.update_parameters`` for the sweep's tasks."""
        extra = {"signal": f"USR1@{self.signal_delay_s}", **_sbatch_pairs(self.sbatch_args)}
        params: dict[str, Any] = {
            "time": parse_time(self.time), "cpus_per_task": self.cpus_per_task or task.threads,
            "ntasks_per_node": 1, "nodes": 1, "job_name": "protocolscope",
            "signal_delay_s": self.signal_delay_s, "additional_parameters": extra}
        if self.partition:
            params["partition"] = self.partition
        if self.mem:
            params["mem"] = self.mem
        limit = self.array_parallelism or workers
        if limit:
            params["array_parallelism"] = limit
        return params
