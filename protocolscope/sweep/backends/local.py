"""The local backend: a process pool on this machine, one task per worker.

Workers come from a fresh "forkserver" process on Linux (torch is imported once, the
driver is never forked) and are spawned elsewhere.  They stop when the driver dies, by
any signal (:func:`_worker_init`), after checkpointing the run they train.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from protocolscope.sweep.backends.base import Backend, memory_needs
from protocolscope.sweep.summary import result_of
from protocolscope.sweep.task import RunResult, Task
from protocolscope.sweep.worker import run_task
from protocolscope.training import signals

#: Linux prctl option: the signal a process gets when its parent dies
PR_SET_PDEATHSIG = 1
#: seconds a signalled worker may take to finish its epoch and checkpoint
STOP_GRACE_S = 10.0
#: seconds between two looks of a worker's watchdog at the driver
WATCH_INTERVAL_S = 1.0


def _process_start(pid: int) -> str | None:
    """A process's start time (Linux /proc), None if there is no live such process.

    With the pid it identifies a process: a dead driver's pid may be reused, and a
    killed driver stays a zombie (still "alive" for ``os.kill(pid, 0)``) until reaped.
    """
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
    return None if fields[0] in ("Z", "X") else fields[19]


def _driver_alive(pid: int, start: str | None) -> bool:
    if start is not None:
        return _process_start(pid) == start
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists, another user's
    return True


def _worker_init(driver_pid: int) -> None:
    """Runs first in every local worker: make it stop when the driver dies, by any signal.

    Why three parts: the driver may die by SIGKILL, which it cannot handle, so the
    workers must notice by themselves.  (1) ``prctl(PR_SET_PDEATHSIG, SIGTERM)`` has the
    kernel signal the worker when its parent dies; on Linux that parent is the
    forkserver, which exits as soon as the driver is gone (it reads EOF on a pipe from
    the driver).  (2) A watchdog thread polls the driver itself, so a worker whose parent
    died before prctl, or on a platform without prctl, still stops within a second or
    two.  (3) The stop signals (:mod:`protocolscope.training.signals`: SIGTERM, SIGINT, SIGUSR1)
    ask the run to checkpoint its current epoch, then the worker exits with 128 + signum,
    at most :data:`STOP_GRACE_S` later; an idle worker exits at once.  Rerunning the
    sweep resumes the runs.
    """
    signals.install(idle="exit", grace_s=STOP_GRACE_S)
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watchdog below still notices
    start = _process_start(driver_pid) if sys.platform.startswith("linux") else None
    if start is None and sys.platform.startswith("linux") and not _driver_alive(driver_pid,
                                                                                 None):
        os._exit(128 + signal.SIGTERM)  # the driver died before this worker started
    threading.Thread(target=_watch_driver, args=(driver_pid, start), daemon=True,
                     name="protocolscope-driver-watchdog").start()


def _watch_driver(driver_pid: int, start: str | None) -> None:
    while _driver_alive(driver_pid, start):
        time.sleep(WATCH_INTERVAL_S)
    os.kill(os.getpid(), signal.SIGTERM)  # the handler, in the main thread


def _local_task(task: Task) -> list[RunResult]:
    """A task in a pool worker; a worker whose stop signal came in exits (checkpointed),
    with one line per stopped run."""
    results = run_task(task)
    status = signals.exit_status()
    if status is not None:
        for result in results:
            if result.status == "stopped":
                # one write of the whole line: workers stopping together share stderr,
                # and print()'s separate write of the newline let two lines run into one
                line = f"protocolscope: {result.name}: {result.error}\n"
                try:
                    sys.stderr.flush()
                    os.write(sys.stderr.fileno(), line.encode())
                except (AttributeError, OSError, ValueError):  # a stderr without a file
                    print(line, end="", file=sys.stderr, flush=True)
        os._exit(status)
    return results


class LocalBackend(Backend):
    """``--backend local``: a ``ProcessPoolExecutor`` of ``workers`` processes."""

    name = "local"

    def describe(self, n_tasks: int) -> str:
        return f"{self._workers(n_tasks)} local workers"

    def _workers(self, n_tasks: int) -> int:
        return min(self.context.workers, max(1, n_tasks))

    def check_memory(self, tasks: Sequence[Task], force: bool) -> None:
        """The ``workers`` largest tasks may run at once: their sum must fit now."""
        from protocolscope.training.memory import available_memory, check_held_at_once

        if force or not tasks:
            return
        needs = sorted(memory_needs(tasks), key=lambda item: -item[1])
        workers = self._workers(len(tasks))
        check_held_at_once(needs[:workers], available_memory(),
                           f"on {workers} local worker{'s' if workers > 1 else ''}")

    def submit(self, tasks: Sequence[Task]) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # Never fork this process (it may hold torch's threads): "forkserver" forks fresh
        # workers from a clean server that imported torch once; "spawn" where there is none.
        if sys.platform.startswith("linux"):
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload(["protocolscope.sweep", "protocolscope.training.loop"])
        else:  # macOS and Windows: spawn, their safe default
            context = multiprocessing.get_context("spawn")
        self._pool = ProcessPoolExecutor(max_workers=self._workers(len(tasks)),
                                         mp_context=context, initializer=_worker_init,
                                         initargs=(os.getpid(),))
        self._futures = {self._pool.submit(_local_task, task): task for task in tasks}

    def collect(self) -> Iterator[RunResult]:
        from concurrent.futures import as_completed

        for future in as_completed(self._futures):
            try:
                results = future.result()
            except Exception as err:  # the worker process died (BrokenProcessPool) or similar
                results = [result_of(run.name, Path(run.out), "failed",
                                     f"worker process failed: {err}")
                           for run in self._futures[future].runs]
            yield from results
        self._pool.shutdown(wait=True)

    def progress(self) -> dict[str, str]:
        def state(future: Any) -> str:
            if future.done():
                return "failed" if future.exception() else "done"
            return "running" if future.running() else "pending"

        return {task.name: state(f) for f, task in getattr(self, "_futures", {}).items()}

    def cancel(self) -> None:
        """SIGTERM to every worker (each checkpoints the epoch it is in and exits,
        :func:`_worker_init`), then the pool is shut down without waiting."""
        pool = getattr(self, "_pool", None)
        if pool is None:
            return
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            try:  # the executor keeps no public list of its processes
                process.terminate()
            except (OSError, ValueError, AttributeError):
                pass
        pool.shutdown(wait=False, cancel_futures=True)
