"""The Slurm backend: one Slurm array task per sweep task, submitted through submitit.

The driver submits the sweep's tasks (a population per task, as on the other backends)
as one job array (``sbatch`` through :mod:`submitit`), with the options of
:class:`SlurmOptions` (CLI flags or the spec's ``[slurm]`` table), and its logs, the
pickled tasks and their results under ``DIR/slurm/``.  Every array task trains its runs
in their run directories under ``DIR``, which must be on a filesystem the nodes share.

Preemption and time limits lose at most an epoch: each task asks Slurm for SIGUSR1
``signal_delay_s`` seconds before its time limit (``--signal=USR1@S``) and catches the
stop signals (:mod:`protocolscope.training.signals`, and submitit's SIGUSR2): the run finishes
its epoch, checkpoints, and the task requeues itself (``scontrol requeue``, what
submitit's checkpointing does; :meth:`SlurmTask.checkpoint` is also submitit's hook).
The requeued task finds the checkpoint and resumes.  A task that Slurm itself
requeues or preempts (``scontrol requeue``, a preemption with SIGTERM) checkpoints the
same way and leaves the requeue to Slurm.

The driver follows the jobs with ``squeue`` / ``scontrol show job`` (``sacct`` where the
cluster has accounting) and reports each task pending, running, requeued, done or
failed (with Slurm's reason, e.g. a task over its memory limit: ``OUT_OF_MEMORY`` or the
``exceeded memory limit`` line of its log); ``DIR/slurm/jobs.json`` keeps the job of
every task, so that a sweep run again collects the jobs still queued or running instead
of submitting their runs twice, skips the finished runs and resumes the others.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocolscope.errors import ProtocolscopeError
from protocolscope.runs.storage import atomic_write_text
from protocolscope.sweep.backends.base import Backend, memory_needs
from protocolscope.sweep.slurm_options import SlurmOptions, parse_time
from protocolscope.sweep.summary import one_line, result_of
from protocolscope.sweep.task import RunResult, Task
from protocolscope.sweep.worker import run_task
from protocolscope.training import signals

SUBMITIT_MISSING = 'the slurm backend needs submitit: pip install "protocolscope[slurm]"'
#: the sweep directory's folder of Slurm logs, pickled tasks and results
SLURM_DIR = "slurm"
JOBS_FILE = "jobs.json"
#: seconds between two looks of the driver at its jobs
POLL_S = 2.0
#: seconds a job Slurm calls COMPLETED has to show its result file (a shared filesystem
#: may show it late) before it counts as failed
RESULT_WAIT_S = 60.0
#: Slurm job states, by what they mean for a task
_RUNNING = {"RUNNING", "CONFIGURING", "COMPLETING", "SUSPENDED", "STAGE_OUT", "SIGNALING",
            "RESIZING"}
_REQUEUED = {"REQUEUED", "REQUEUE_FED", "REQUEUE_HOLD", "PREEMPTED", "RESV_DEL_HOLD"}
_FAILED = {"FAILED", "OUT_OF_MEMORY", "TIMEOUT", "CANCELLED", "NODE_FAIL", "BOOT_FAIL",
           "DEADLINE", "SPECIAL_EXIT", "REVOKED"}


# ------------------------------------------------------------------ the task in a job


class SlurmTask:
    """The callable a Slurm array task runs (pickled by submitit): a sweep task, trained
    in its run directories, stopped and requeued by signals (module docstring)."""

    def __init__(self, task: Task) -> None:
        self.task = task

    def __call__(self) -> list[RunResult]:
        extra = (signal.SIGUSR2,) if hasattr(signal, "SIGUSR2") else ()
        restore = signals.install(idle="raise", signals=(*signals.STOP_SIGNALS, *extra))
        try:
            results = run_task(self.task)
        except signals.Interrupted:  # between two runs, or before one: nothing to save
            results = []
        finally:
            restore()
        signum = signals.received()
        if signum is not None:  # checkpointed: come back from it
            requeued = _requeue_self()
            print(f"protocolscope: {signals.stopped_message(signum, requeued)}",
                  file=sys.stderr, flush=True)
            sys.stderr.flush()
            os._exit(128 + signum)
        return results

    def checkpoint(self) -> Any:
        """submitit's checkpointing hook: run the same task again (it resumes)."""
        import submitit

        return submitit.helpers.DelayedSubmission(SlurmTask(self.task))


def _job_id() -> str | None:
    env = os.environ
    if env.get("SLURM_ARRAY_JOB_ID") and env.get("SLURM_ARRAY_TASK_ID"):
        return f"{env['SLURM_ARRAY_JOB_ID']}_{env['SLURM_ARRAY_TASK_ID']}"
    return env.get("SLURM_JOB_ID")


def _requeue_self() -> str:
    """Requeue this job if Slurm is not already ending it (a cancel stays a cancel; a
    requeue or preemption by Slurm is Slurm's); returns what happened, for the log."""
    job = _job_id()
    if job is None:
        return "checkpointed (not in a Slurm job)"
    info = job_info([job]).get(job)
    if info is not None and info.state not in _RUNNING - {"COMPLETING"}:
        return f"checkpointed; Slurm has job {job} {info.state}, leaving it to Slurm"
    try:
        subprocess.run(["scontrol", "requeue", job], check=True, timeout=60,
                       capture_output=True, text=True)
    except (OSError, subprocess.SubprocessError) as err:
        return f"checkpointed; could not requeue job {job}: {one_line(str(err))}"
    return f"checkpointed; requeued job {job}"


# ------------------------------------------------------------------ watching the jobs


@dataclass(frozen=True)
class JobInfo:
    """What Slurm says of a job: its state, reason, exit code and restarts."""

    state: str
    reason: str = ""
    exit_code: str = ""
    restarts: int = 0


def _scontrol_records(text: str) -> Iterator[dict[str, str]]:
    for line in text.splitlines():
        record = {}
        for item in line.split():
            key, sep, value = item.partition("=")
            if sep:
                record[key] = value
        if record:
            yield record


def job_info(job_ids: Sequence[str]) -> dict[str, JobInfo]:
    """``{job id: JobInfo}`` of the jobs Slurm still knows (``scontrol show job``, else
    ``sacct``); array tasks are ``ARRAY_TASK``."""
    wanted = set(job_ids)
    found: dict[str, JobInfo] = {}
    for base in sorted({j.split("_")[0] for j in wanted}):
        try:
            text = subprocess.run(["scontrol", "show", "job", "-o", base], timeout=30,
                                  capture_output=True, text=True).stdout
        except (OSError, subprocess.SubprocessError):
            text = ""
        for record in _scontrol_records(text):
            if record.get("ArrayJobId") and record.get("ArrayTaskId", "").isdigit():
                key = f"{record['ArrayJobId']}_{record['ArrayTaskId']}"
            else:
                key = record.get("JobId", "")
            if key in wanted:
                found[key] = JobInfo(state=record.get("JobState", "UNKNOWN"),
                                     reason=record.get("Reason", ""),
                                     exit_code=record.get("ExitCode", ""),
                                     restarts=int(record.get("Restarts", "0") or 0))
    missing = wanted - set(found)
    if missing:
        found.update(_sacct_info(sorted(missing)))
    return found


def _sacct_info(job_ids: Sequence[str]) -> dict[str, JobInfo]:
    try:
        text = subprocess.run(["sacct", "-n", "-P", "-X", "-o", "JobID,State,ExitCode,Reason",
                               "-j", ",".join(job_ids)], timeout=30, capture_output=True,
                              text=True).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    found = {}
    for line in text.splitlines():
        parts = line.split("|")
        if len(parts) >= 4 and parts[0] in job_ids:
            found[parts[0]] = JobInfo(state=parts[1].split()[0], exit_code=parts[2],
                                      reason=parts[3])
    return found


def task_state(info: JobInfo | None, has_result: bool) -> str:
    """pending, running, requeued, done or failed (:data:`~.base.STATES`)."""
    if has_result:
        return "done"
    if info is None:
        return "failed"  # Slurm forgot it and it left no result
    if info.state == "PENDING":
        return "requeued" if info.restarts else "pending"
    if info.state in _RUNNING:
        return "running"
    if info.state in _REQUEUED:
        return "requeued"
    if info.state == "COMPLETED" or info.state not in _FAILED:
        return "running"  # the result file is on its way (a shared filesystem's delay)
    return "failed"


def _log_reason(log: Path) -> str:
    """The line of a task's log that says why Slurm ended it (memory, time, cancel)."""
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    for line in lines:
        if "slurmstepd" in line and ("memory" in line or "CANCELLED" in line
                                     or "TIME LIMIT" in line):
            return line.strip()
    return ""


@dataclass
class _Job:
    """A submitted task and its job."""

    task: Task
    job: Any  # submitit.SlurmJob
    state: str = "pending"
    restarts: int = 0
    seen_at: float = field(default_factory=time.monotonic)
    completed_at: float | None = None  # when Slurm first said COMPLETED without a result

    @property
    def job_id(self) -> str:
        return str(self.job.job_id)


class SlurmBackend(Backend):
    """``--backend slurm`` (module docstring)."""

    name = "slurm"

    @classmethod
    def available(cls) -> None:
        try:
            import submitit  # noqa: F401
        except ImportError:
            raise ProtocolscopeError(SUBMITIT_MISSING) from None

    @property
    def options(self) -> SlurmOptions:
        return self.context.options or SlurmOptions()

    @property
    def folder(self) -> Path:
        return self.context.out / SLURM_DIR

    def describe(self, n_tasks: int) -> str:
        o = self.options
        where = f"partition {o.partition}" if o.partition else "the default partition"
        mem = f", {o.mem} each" if o.mem else ""
        return (f"Slurm, {n_tasks} array tasks on {where}, time limit "
                f"{parse_time(o.time)} min{mem}")

    def population_split(self) -> int:
        """One Slurm task per population, unless ``--workers`` asks for that many tasks."""
        return self.context.workers if self.context.workers_given else 1

    def check_memory(self, tasks: Sequence[Task], force: bool) -> None:
        """Each task holds its population's runs at once: each must fit in ``mem``."""
        from protocolscope.training.memory import check_held_at_once, parse_mem

        if force or not self.options.mem:
            return
        limit = parse_mem(self.options.mem)
        for name, need in memory_needs(tasks):
            check_held_at_once([(name, need)], limit,
                               f"in a Slurm task of --mem {self.options.mem}")

    def submit(self, tasks: Sequence[Task]) -> None:
        import submitit

        self.folder.mkdir(parents=True, exist_ok=True)
        self._jobs: list[_Job] = self._live_jobs()
        taken = {run.name for job in self._jobs for run in job.task.runs}
        fresh = [t for t in tasks if not {r.name for r in t.runs} & taken]
        if fresh:
            executor = submitit.SlurmExecutor(folder=self.folder, python=sys.executable)
            executor.update_parameters(**self.options.executor_parameters(
                fresh[0], self.context.workers if self.context.workers_given else None))
            try:
                jobs = executor.submit_array([SlurmTask(task) for task in fresh])
            except Exception as err:  # sbatch refused: no Slurm here, a bad partition, ...
                raise ProtocolscopeError(f"sbatch failed: {one_line(str(err))}") from None
            self._jobs += [_Job(task=t, job=j) for t, j in zip(fresh, jobs, strict=True)]
        for job in self._jobs:
            self.context.say(f"slurm job {job.job_id}: {job.task.name}")
        self._write_jobs()

    def _live_jobs(self) -> list[_Job]:
        """The jobs of an earlier sitting of this sweep that are still queued or running."""
        import submitit

        try:
            recorded = json.loads((self.folder / JOBS_FILE).read_text())["jobs"]
        except (OSError, ValueError, KeyError, TypeError):
            return []
        infos = job_info([entry["job_id"] for entry in recorded])
        live = []
        for entry in recorded:
            info = infos.get(entry["job_id"])
            if info is None or task_state(info, False) not in ("pending", "running",
                                                                "requeued"):
                continue
            try:
                task = Task(runs=tuple(_run_task_of(r) for r in entry["runs"]))
            except (KeyError, TypeError):
                continue
            job = submitit.SlurmJob(folder=self.folder, job_id=entry["job_id"])
            live.append(_Job(task=task, job=job))
            self.context.say(f"slurm job {entry['job_id']} of an earlier sitting is "
                             f"{task_state(info, False)}: collecting it")
        return live

    def _write_jobs(self) -> None:
        atomic_write_text(self.folder / JOBS_FILE, json.dumps({"jobs": [
            {"job_id": j.job_id, "task": j.task.name, "state": j.state,
             "restarts": j.restarts, "runs": [dataclasses.asdict(r) for r in j.task.runs]}
            for j in self._jobs]}, indent=1) + "\n")

    def progress(self) -> dict[str, str]:
        return {job.task.name: job.state for job in getattr(self, "_jobs", [])}

    def collect(self) -> Iterator[RunResult]:
        open_jobs = list(self._jobs)
        while open_jobs:
            infos = job_info([j.job_id for j in open_jobs])
            changed = False
            for job in list(open_jobs):
                info = infos.get(job.job_id)
                has_result = job.job.paths.result_pickle.exists()
                state = task_state(info, has_result)
                if state == "failed" and info is None and \
                        time.monotonic() - job.seen_at < 3 * POLL_S:
                    continue  # just submitted: Slurm may not list it for a moment
                if info is not None and info.state == "COMPLETED" and not has_result:
                    job.completed_at = job.completed_at or time.monotonic()
                    if time.monotonic() - job.completed_at > RESULT_WAIT_S:
                        state = "failed"  # it ended well but left no result
                restarts = info.restarts if info is not None else job.restarts
                if (state, restarts) != (job.state, job.restarts):
                    job.state, job.restarts = state, restarts
                    again = f" (restart {restarts})" if restarts else ""
                    self.context.say(f"slurm job {job.job_id} {job.task.name}: {state}{again}")
                    changed = True
                if state in ("done", "failed"):
                    open_jobs.remove(job)
                    yield from self._results(job, info)
            if changed:
                self._write_jobs()
            if open_jobs and not self.options.wait:
                for job in open_jobs:
                    status = "running" if job.state == "running" else "pending"
                    for run in job.task.runs:
                        yield result_of(run.name, Path(run.out), status,
                                        f"slurm job {job.job_id} {job.state}")
                return
            if open_jobs:
                time.sleep(POLL_S)
        self._write_jobs()

    def _results(self, job: _Job, info: JobInfo | None) -> list[RunResult]:
        runs = job.task.runs
        if job.state == "done":
            try:
                return list(job.job.result())
            except Exception as err:  # noqa: BLE001 - the task raised in its job
                lines = [line for line in str(err).splitlines() if line.strip()]
                why = lines[-1] if lines else str(err)
                return [result_of(r.name, Path(r.out), "failed",
                                  f"slurm job {job.job_id} raised: {why}") for r in runs]
        if info is None:
            why = "Slurm no longer knows the job and it left no result"
        else:
            why = f"{info.state} ({info.reason}, exit code {info.exit_code})"
        log = _log_reason(Path(job.job.paths.stderr)) or _log_reason(Path(job.job.paths.stdout))
        detail = f": {log}" if log else ""
        logs = f"; log {job.job.paths.stderr}"
        return [result_of(r.name, Path(r.out), "failed",
                          f"slurm job {job.job_id} {why}{detail}{logs}") for r in runs]

    def cancel(self) -> None:
        """The driver stops early (Ctrl-C, an error): ``scancel`` the jobs not finished.
        Slurm sends them SIGTERM first: a running task checkpoints its epoch and, its job
        cancelled, does not requeue; a rerun resumes them.  (``--no-wait`` leaves the jobs
        to run without the driver.)"""
        jobs = [j.job_id for j in getattr(self, "_jobs", []) if j.state not in ("done",
                                                                                 "failed")]
        if jobs:
            try:
                subprocess.run(["scancel", *jobs], timeout=60, capture_output=True)
            except (OSError, subprocess.SubprocessError):
                pass
            self._write_jobs()


def _run_task_of(data: dict[str, Any]) -> Any:
    from protocolscope.sweep.task import RunTask
    from protocolscope.training.runoptions import RunOptions

    return RunTask(name=data["name"], config=data["config"], out=data["out"],
                   options=RunOptions.from_dict(data["options"]), key=data.get("key", ""))
