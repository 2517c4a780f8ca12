"""Sweeps: many training runs from one small TOML spec, on a process pool, Ray or Slurm.

The package's parts, in the order a sweep uses them:

* :mod:`~protocolscope.sweep.spec`: the spec and its runs (:func:`load_spec`);
* :mod:`~protocolscope.sweep.task`: the typed tasks a backend trains (:class:`RunTask`,
  :class:`Task`, populations: :func:`group_populations`) and their :class:`RunResult`;
* :mod:`~protocolscope.sweep.worker`: one task as every worker trains it (:func:`run_task`);
* :mod:`~protocolscope.sweep.backends`: where the tasks run, one interface
  (:class:`~protocolscope.sweep.backends.base.Backend`: submit, progress, collect,
  cancel) and three backends, ``local``, ``ray`` and ``slurm``;
* :mod:`~protocolscope.sweep.summary`: ``summary.csv``.

:func:`run_sweep` validates every run's config before it starts any, skips the
finished runs, resumes the interrupted ones, reports a failing run without stopping
the others and finally writes ``summary.csv`` (one row per run) atomically.  A run
whose directory another live process holds (:mod:`protocolscope.runs.rundir`) is reported
``held`` and left alone.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

from protocolscope.errors import ProtocolscopeError, require
from protocolscope.runs.storage import atomic_write_text
from protocolscope.sweep.backends import (
    BACKENDS,
    DEFAULT_BACKEND,
    Backend,
    BackendContext,
    SlurmOptions,
    backend_class,
)
from protocolscope.sweep.backends.local import (
    STOP_GRACE_S,
    WATCH_INTERVAL_S,
    _driver_alive,
    _process_start,
    _worker_init,
)
from protocolscope.sweep.backends.ray import (
    RAY_MAX_RETRIES,
    RAY_MISSING,
    SCRATCH_ENV,
    SYNC_SECONDS,
    RunMailbox,
    _remote_task,
    read_run_files,
    run_task_remote,
    write_run_files,
)
from protocolscope.sweep.spec import (
    FIELD_DEFAULTS,
    FIELD_TYPES,
    SPEC_KEYS,
    SweepRun,
    SweepSpec,
    format_value,
    load_spec,
    parse_spec,
)
from protocolscope.sweep.summary import (
    SUMMARY_FIELDS,
    SweepResult,
    metrics_summary,
    result_of,
    write_summary,
)
from protocolscope.sweep.task import RunResult, RunTask, Task, group_populations, single_tasks
from protocolscope.sweep.worker import plan_run, run_one, run_population, run_task
from protocolscope.training.runoptions import RunOptions

__all__ = [
    "BACKENDS", "DEFAULT_BACKEND", "FIELD_DEFAULTS", "FIELD_TYPES", "RAY_MAX_RETRIES",
    "RAY_MISSING", "SCRATCH_ENV", "SPEC_KEYS", "STOP_GRACE_S", "SUMMARY_FIELDS",
    "SYNC_SECONDS", "WATCH_INTERVAL_S", "Backend", "BackendContext", "RunMailbox",
    "RunOptions", "RunResult", "RunTask", "SlurmOptions", "SweepResult", "SweepRun",
    "SweepSpec", "Task", "_driver_alive", "_process_start", "_remote_task", "_worker_init",
    "default_workers", "format_value", "group_populations", "load_spec", "metrics_summary",
    "parse_spec", "plan_run", "read_run_files", "run_one", "run_population", "run_sweep",
    "run_task", "run_task_remote", "write_run_files",
]


def default_workers(spec: SweepSpec) -> int:
    """One run per core: ``os.cpu_count() // threads`` (at least 1)."""
    threads = max(run.config.threads for run in spec.runs)
    return max(1, (os.cpu_count() or 1) // threads)


def _slurm_options(spec: SweepSpec, slurm: SlurmOptions | dict[str, Any] | None
                   ) -> SlurmOptions:
    """The spec's ``[slurm]`` table, with ``slurm`` (options, or flags: None = not given)
    on top."""
    if isinstance(slurm, SlurmOptions):
        return slurm
    base = SlurmOptions.from_table(spec.slurm, spec.source) if spec.slurm else SlurmOptions()
    return base.merged(slurm or {})


def run_sweep(
    spec: SweepSpec | str | Path,
    out_dir: str | Path,
    *,
    backend: str = DEFAULT_BACKEND,
    workers: int | None = None,
    address: str | None = None,
    quiet: bool = False,
    population: bool = True,
    options: RunOptions | None = None,
    slurm: SlurmOptions | dict[str, Any] | None = None,
    **run_options: Any,
) -> SweepResult:
    """Run every run of ``spec`` under ``out_dir``; write ``out_dir/summary.csv``.

    Parameters
    ----------
    spec : SweepSpec, str or Path
        The spec, or the path of its TOML file.
    out_dir : str or Path
        The sweep directory: one run directory per run.
    backend : str
        One of :data:`BACKENDS` (``local``, ``ray``, ``slurm``).
    workers : int, optional
        Tasks at a time (default: one run per core, :func:`default_workers`).
    address : str, optional
        The Ray cluster (``ray`` only).
    quiet : bool
        Progress lines on stderr only for failures and held runs.
    population : bool
        Runs that differ only in their seed train as one population per task
        (:func:`group_populations`, docs/population.md); False: one run per task.
    options : RunOptions, optional
        How every run trains; ``run_options`` (``checkpoint_every=``,
        ``checkpoint_seconds=``, ``tensorboard=``, ``force=``, ``snapshot_every=``)
        override its fields.
    slurm : SlurmOptions or dict, optional
        The Slurm backend's options, over the spec's ``[slurm]`` table.
    """
    spec = spec if isinstance(spec, SweepSpec) else load_spec(spec)
    cls = backend_class(backend)
    require(workers is None or (isinstance(workers, int) and workers > 0),
            f"workers must be a positive integer, got {workers!r}")
    unknown = sorted(set(run_options) - set(RunOptions().to_dict()))
    require(not unknown, f"run_sweep() got an unknown option {unknown[:1]}")
    opts = RunOptions(**{**(options or RunOptions()).to_dict(), **run_options})
    require(address is None or backend == "ray", "--address is for the ray backend")
    slurm_opts = _slurm_options(spec, slurm) if backend == "slurm" else None
    cls.available()
    if opts.tensorboard:
        from protocolscope.runs.rundir import summary_writer_class

        summary_writer_class()  # fail now, not in every run
    out = Path(out_dir)
    require(not out.exists() or out.is_dir(), f"sweep directory {out} is not a directory")

    def say(line: str, always: bool = False) -> None:
        if always or not quiet:
            print(f"sweep: {line}", file=sys.stderr, flush=True)

    # Runs seen finished here are skipped without a task; every other run's worker plans
    # it again where its files are (a Ray cluster may see a directory this machine doesn't).
    results: dict[str, RunResult] = {}
    runs, resumed = [], 0
    for run in spec.runs:
        action, _ = plan_run(run.config, out / run.name)
        if action == "skip":
            results[run.name] = result_of(run.name, out / run.name, "skipped")
            continue
        resumed += action == "resume"
        runs.append(RunTask(name=run.name, config=run.config.to_dict(),
                            out=str((out / run.name).absolute()), options=opts))
    n_workers = workers or default_workers(spec)
    chosen = cls(BackendContext(out=out, workers=n_workers, workers_given=workers is not None,
                                address=address, options=slurm_opts, say=say))
    tasks = group_populations(runs, chosen.population_split()) if population else \
        single_tasks(runs)
    chosen.check_memory(tasks, opts.force)  # before anything is written
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ProtocolscopeError(f"cannot create sweep directory {out}: {err.strerror}") from None
    if spec.text:
        atomic_write_text(out / "spec.toml", spec.text)
    skipped = len(results)
    pops = sum(t.is_population for t in tasks)
    grouped = f", as {pops} populations and {len(tasks) - pops} single runs" if pops else ""
    say(f"{len(spec.runs)} runs in {out}: {skipped} finished (skipped), {resumed} to resume, "
        f"{len(runs) - resumed} to start{grouped}; {chosen.describe(len(tasks))}")

    start = time.perf_counter()

    def report(result: RunResult) -> None:
        results[result.name] = result
        head = f"[{len(results) - skipped}/{len(runs)}]"
        if result.status == "failed":
            say(f"{head} FAILED {result.name}: {result.error}", always=True)
        elif result.status in ("held", "stopped", "pending", "running"):
            say(f"{head} {result.status} {result.name}: {result.error}", always=True)
        else:
            s = result.summary
            say(f"{head} {result.status} {result.name}: epoch {s['final_epoch']}, "
                f"test normalised {s['final_test_normalised']} "
                f"(best {s['best_test_normalised']}), "
                f"{time.perf_counter() - start:.1f} s into the sweep")

    if tasks:
        try:
            chosen.submit(tasks)
            for result in chosen.collect():
                report(result)
        except BaseException:
            chosen.cancel()
            raise
    return write_summary(spec, out, results)
