"""The Ray backend: one Ray task per sweep task, whose run files come home.

On Ray every run comes home: a task trains in a scratch directory of its node and
ships the run's files to a mailbox actor on the driver's node as they change; the
driver writes them into its own run directories.  A task whose worker or node dies is
retried by Ray from the last checkpoint that reached the driver (:class:`RayBackend`,
docs/sweeps.md "How runs come home").
"""

from __future__ import annotations

import json
import os
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from protocolscope.errors import ProtocolscopeError, require
from protocolscope.runs import rundir
from protocolscope.runs.storage import atomic_write_text
from protocolscope.sweep.backends.base import Backend
from protocolscope.sweep.backends.local import _driver_alive
from protocolscope.sweep.summary import one_line, result_of
from protocolscope.sweep.task import RunResult, Task
from protocolscope.sweep.worker import run_task

RAY_MISSING = 'the ray backend needs Ray: pip install "protocolscope[ray]"'
# ------------------------------------------------- Ray: runs that come home

#: seconds between two looks of a Ray task at its run files: it ships what changed
SYNC_SECONDS = 2.0
#: times Ray runs a task again after its worker process or its node died
RAY_MAX_RETRIES = 3
#: the directory a Ray task trains in on its node (default: the node's temp directory)
SCRATCH_ENV = "PROTOCOLSCOPE_SCRATCH"
_CHECKPOINT = rundir.CHECKPOINT_FILE
_METRICS = rundir.METRICS_FILE


def _shippable(rel: str) -> bool:
    """Whether a run directory's file travels: not its lock, nor a temporary file."""
    name = rel.rsplit("/", 1)[-1]
    return name != ".lock" and not (name.startswith(".") and name.endswith(".tmp"))


def _run_paths(directory: Path) -> list[tuple[str, Path]]:
    """(relative posix path, path) of a run directory's files, ``checkpoint.pt`` first."""
    if not directory.is_dir():
        return []
    found = [(p.relative_to(directory).as_posix(), p) for p in directory.rglob("*")
             if p.is_file() and not p.is_symlink()]
    found = [(rel, p) for rel, p in found if _shippable(rel)]
    return sorted(found, key=lambda item: (item[0] != _CHECKPOINT, item[0]))


def read_run_files(directory: str | Path) -> dict[str, bytes]:
    """A run directory's files as ``{relative path: bytes}`` (its lock and temporary
    files left out), ``checkpoint.pt`` read first: every ``metrics.csv`` row up to its
    epoch is then in the copy, so the copy resumes exactly."""
    files = {}
    for rel, path in _run_paths(Path(directory)):
        try:
            data = path.read_bytes()
        except FileNotFoundError:  # replaced or removed since the listing
            continue
        files[rel] = _whole_lines(data) if rel == _METRICS else data
    return files


def _whole_lines(data: bytes) -> bytes:
    """``metrics.csv`` up to its last complete line (a row being appended stays behind)."""
    return data[:data.rfind(b"\n") + 1]


def _safe_rel(rel: str) -> Path:
    parts = Path(rel).parts
    require(bool(parts) and not Path(rel).is_absolute() and ".." not in parts,
            f"a Ray task sent a file outside its run directory: {rel!r}")
    return Path(*parts)


def write_run_files(directory: str | Path, files: dict[str, bytes],
                    manifest: list[str] | None = None) -> None:
    """Write files a Ray task shipped into ``directory``, each atomically, ``checkpoint.pt``
    last (a crash in between leaves the old checkpoint with at least its metrics rows);
    with ``manifest`` (the task's final list of files) remove the files not in it."""
    from protocolscope.runs.storage import atomic_write_bytes

    directory = Path(directory)
    for rel in sorted(files, key=lambda r: (r == _CHECKPOINT, r)):
        path = directory / _safe_rel(rel)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ProtocolscopeError(f"cannot create {path.parent}: {err.strerror}") from None
        atomic_write_bytes(path, files[rel])
    if manifest is not None:
        keep = set(manifest)
        for rel, path in _run_paths(directory):
            if rel not in keep:
                path.unlink(missing_ok=True)


class RunMailbox:
    """The driver's end of the Ray backend, run as a Ray actor on the driver's node.

    A task ``pull``\\ s a run's files (the driver ``seed``\\ ed them from its own copy;
    a retry gets what the last attempt had shipped) with a new attempt number, trains in
    a scratch directory of its node and ``push``\\ es the files that changed; the driver
    ``drain``\\ s the pushes and writes them.  A push of an older attempt than the last
    pull (a worker Ray gave up on, still running) is refused, so it can never overwrite
    the retry's files.  A plain class: :func:`_run_ray` makes it an actor.
    """

    def __init__(self) -> None:
        self._files: dict[str, dict[str, bytes]] = {}
        self._attempts: dict[str, int] = {}
        self._queue: list[tuple[str, dict[str, bytes], list[str] | None]] = []

    def seed(self, name: str, files: dict[str, bytes]) -> None:
        self._files[name] = dict(files)

    def pull(self, name: str) -> tuple[int, dict[str, bytes]]:
        attempt = self._attempts.get(name, 0) + 1
        self._attempts[name] = attempt
        return attempt, dict(self._files.get(name, {}))

    def push(self, attempts: dict[str, int], files: dict[str, dict[str, bytes]],
             manifests: dict[str, list[str]] | None = None) -> bool:
        """Take the files of a task's runs (``{run: {relative path: bytes}}``) as one
        push: all of them, or none if any run has been pulled since by a newer attempt.
        ``manifests`` (the final push) lists each run's files: the others are dropped."""
        if any(self._attempts.get(name) != attempt for name, attempt in attempts.items()):
            return False
        for name in attempts:
            current = self._files.setdefault(name, {})
            current.update(files.get(name, {}))
            manifest = None if manifests is None else manifests[name]
            if manifest is not None:
                for rel in set(current) - set(manifest):
                    del current[rel]
            if name in files or manifest is not None:
                self._queue.append((name, files.get(name, {}), manifest))
        return True

    def drain(self) -> list[tuple[str, dict[str, bytes], list[str] | None]]:
        queue, self._queue = self._queue, []
        return queue

    def forget(self, name: str) -> None:
        self._files.pop(name, None)  # the attempt number stays: a stale push stays refused


class _Shipper:
    """Ships a task's run files to the mailbox, in one push for all the task's runs: right
    after every checkpoint (a training callback's ``on_checkpoint``: every member's
    ``checkpoint.pt`` is then written, so a population's members travel at one epoch),
    the other files that changed every ``interval`` seconds on a thread, and at the end
    whatever changed with the list of all files."""

    def __init__(self, mailbox: Any, runs: list[tuple[str, int, Path]], interval: float):
        self.mailbox, self.runs, self.interval = mailbox, runs, interval
        self._sent: dict[tuple[str, str], tuple[int, int]] = {}
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True,
                                        name="protocolscope-shipper")
        self.refused = False

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._done.set()
        self._thread.join()

    def after_checkpoint(self) -> None:
        self._try(checkpoints=True)

    def _loop(self) -> None:
        while not self._done.wait(self.interval) and not self.refused:
            self._try(checkpoints=False)

    def _try(self, checkpoints: bool) -> None:
        try:
            self.ship(checkpoints)
        except Exception as err:  # noqa: BLE001 - the next push, or the final one, retries
            print(f"protocolscope: warning: shipping run files failed: {one_line(str(err))}",
                  file=sys.stderr, flush=True)

    def ship(self, checkpoints: bool, final: bool = False) -> None:
        import ray

        from protocolscope.training.loop import is_training, request_stop

        with self._lock:
            if self.refused:
                raise ProtocolscopeError("a newer attempt of this task took over")
            files: dict[str, dict[str, bytes]] = {}
            marks = {}
            for name, _, directory in self.runs:
                for rel, path in _run_paths(directory):  # checkpoint.pt first
                    if rel == _CHECKPOINT and not checkpoints:
                        continue  # only consistent with the others right after a checkpoint
                    try:
                        st = path.stat()
                        mark = (st.st_mtime_ns, st.st_size)
                        if self._sent.get((name, rel)) == mark:
                            continue  # the driver has it (the final list keeps it there)
                        data = path.read_bytes()
                    except FileNotFoundError:
                        continue
                    if rel == _METRICS:
                        whole = _whole_lines(data)
                        if len(whole) != len(data):
                            mark = (-1, -1)  # a row was half appended: send it again
                        data = whole
                    files.setdefault(name, {})[rel] = data
                    marks[(name, rel)] = mark
            if not files and not final:
                return
            manifests = ({name: [rel for rel, _ in _run_paths(d)] for name, _, d in self.runs}
                         if final else None)
            attempts = {name: attempt for name, attempt, _ in self.runs}
            if not ray.get(self.mailbox.push.remote(attempts, files, manifests)):
                self.refused = True
                if is_training():
                    request_stop()  # a newer attempt of this task is training elsewhere
                raise ProtocolscopeError("a newer attempt of this task took over")
            self._sent.update(marks)


def run_task_remote(task: Task, mailbox: Any, sync_seconds: float) -> list[RunResult]:
    """A sweep task in a Ray worker: pull its runs' files from the driver, train them in a
    scratch directory of this node (:data:`SCRATCH_ENV`), ship the files home as they
    change (:class:`_Shipper`) and the rest at the end, then remove the scratch copies.

    Each run trains in ``SCRATCH/protocolscope-<sweep key>/<run name>``, emptied first:
    a retry resumes from what reached the driver, never from this node's disk.  Beside it,
    ``<run name>.worker.json`` names the worker process (pid, host, node, attempt); the
    copies of this sweep's attempts on this node whose process is gone are removed first.
    """
    import shutil
    import socket

    import ray

    from protocolscope.training.callbacks import Callback

    class ShipCheckpoints(Callback):
        def on_checkpoint(self, run: Any, epoch: int) -> None:
            shipper.after_checkpoint()

    root = Path(os.environ.get(SCRATCH_ENV) or _temp_dir()) / f"protocolscope-{task.runs[0].key}"
    try:
        node = ray.get_runtime_context().get_node_id()
    except Exception:  # noqa: BLE001 - only for worker.json
        node = None
    _clear_dead_attempts(root)
    shipped, local_runs = [], []
    for run in task.runs:
        local = root / run.name
        shutil.rmtree(local, ignore_errors=True)
        local.mkdir(parents=True, exist_ok=True)
        attempt, files = ray.get(mailbox.pull.remote(run.name))
        write_run_files(local, files)
        atomic_write_text(root / f"{run.name}.worker.json", json.dumps(
            {"pid": os.getpid(), "host": socket.gethostname(), "node": node,
             "attempt": attempt, "run": run.name}) + "\n")
        local_runs.append(run.with_out(str(local)))
        shipped.append((run.name, attempt, local))
    shipper = _Shipper(mailbox, shipped, sync_seconds)
    shipper.start()
    try:
        results = run_task(Task(runs=tuple(local_runs)), callbacks=[ShipCheckpoints()])
    finally:
        shipper.stop()
    shipper.ship(checkpoints=True, final=True)
    for name, _, local in shipped:
        shutil.rmtree(local, ignore_errors=True)
        (root / f"{name}.worker.json").unlink(missing_ok=True)
    try:
        root.rmdir()
    except OSError:
        pass  # another run of the sweep is still here
    return results


def _clear_dead_attempts(root: Path) -> None:
    """Remove this sweep's scratch copies on this node whose worker process is gone (an
    attempt that was killed; its run was retried from the driver's copy)."""
    import shutil
    import socket

    for info_path in root.glob("*.worker.json"):
        try:
            info = json.loads(info_path.read_text())
            pid, name = int(info["pid"]), str(info["run"])
        except (OSError, ValueError, TypeError, KeyError):
            continue
        if info.get("host") != socket.gethostname() or _driver_alive(pid, None):
            continue
        if "/" not in name and name.strip(".") and name == Path(name).name:
            shutil.rmtree(root / name, ignore_errors=True)
        info_path.unlink(missing_ok=True)


def _temp_dir() -> str:
    import tempfile

    return tempfile.gettempdir()


def _remote_task(task: Task, key: str) -> Task:
    """A task as a Ray worker gets it: no driver path in it (``out`` is set there), the
    sweep's scratch key in every run."""
    return Task(runs=tuple(run.with_out("", key) for run in task.runs))


def _sweep_key(out: Path) -> str:
    import hashlib
    import socket

    text = f"{socket.gethostname()}:{out.absolute()}"
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def _claim(task: Task) -> tuple[Task | None, list[Any], list[RunResult]]:
    """Lock the run directories of ``task`` on the driver; a run another process holds is
    ``held`` and left out.  Returns (the task of the rest or None, the locks, the results
    of the runs left out)."""
    from protocolscope.runs.rundir import RunDirHeld, lock_run_dir

    kept, locks, left = [], [], []
    for run in task.runs:
        out = Path(run.out)
        try:
            try:
                out.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                raise ProtocolscopeError(f"cannot create output directory {out}: "
                                         f"{err.strerror}") from None
            locks.append(lock_run_dir(out))
            kept.append(run)
        except RunDirHeld as err:
            left.append(result_of(run.name, out, "held", str(err)))
        except ProtocolscopeError as err:
            left.append(result_of(run.name, out, "failed", str(err)))
    return (Task(runs=tuple(kept)) if kept else None), locks, left


def _mailbox_actor(ray: Any) -> Any:
    """The :class:`RunMailbox` actor, pinned to the driver's node: it lives and dies with
    the driver's node, never with a worker's.  (A soft affinity is not enough: Ray places
    it elsewhere when the driver's node has no CPUs for tasks.)"""
    options: dict[str, Any] = {"num_cpus": 0}
    try:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        node = ray.get_runtime_context().get_node_id()
        options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(node_id=node,
                                                                        soft=False)
    except Exception:  # noqa: BLE001 - e.g. Ray Client: any node will do
        pass
    return ray.remote(RunMailbox).options(**options).remote()


class RayBackend(Backend):
    """``--backend ray``: one Ray task per sweep task (``num_cpus = threads``), at most
    ``workers`` in flight (all of them on a cluster given by ``--address`` unless
    ``--workers`` is given), each retried up to :data:`RAY_MAX_RETRIES` times."""

    name = "ray"

    @classmethod
    def available(cls) -> None:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ProtocolscopeError(RAY_MISSING) from None

    def describe(self, n_tasks: int) -> str:
        address = self.context.address
        return f"Ray at {address}" if address else f"local Ray, {self.context.workers} CPUs"

    def submit(self, tasks: Sequence[Task]) -> None:
        """Start (or join) Ray and the mailbox; the tasks are sent as room frees up in
        :meth:`collect`."""
        try:
            import ray
        except ImportError:
            raise ProtocolscopeError(RAY_MISSING) from None
        self._ray = ray
        address, workers = self.context.address, self.context.workers
        self._started = not ray.is_initialized()  # a caller's ray.init() is used as it is
        if self._started:
            try:
                if address:
                    ray.init(address=address)
                else:
                    ray.init(num_cpus=workers, include_dashboard=False)
            except Exception as err:
                where = f" at {address}" if address else ""
                raise ProtocolscopeError(
                    f"cannot start Ray{where}: {one_line(str(err))}") from None
        self._queue = list(tasks)
        self._limit = workers if self.context.workers_given or not address else len(tasks)
        self._pending: dict[Any, Task] = {}
        self._locks: dict[Any, list[Any]] = {}
        self._mailbox = _mailbox_actor(ray)
        self._remote = ray.remote(run_task_remote)
        self._key = _sweep_key(self.context.out)

    def collect(self) -> Iterator[RunResult]:
        """Per task: lock its run directories here (a run another process holds is
        ``held``), ``seed`` the :class:`RunMailbox` with their files, send the task
        (:func:`run_task_remote`, ``max_retries`` :data:`RAY_MAX_RETRIES`); about every
        second write what the tasks shipped (:func:`write_run_files`); when a task is
        done, write its last files, then yield its results.  Ray retries a task whose
        worker or node died; the retry pulls the mailbox's copy, so it resumes from the
        last checkpoint that reached the driver."""
        ray, mailbox, out = self._ray, self._mailbox, self.context.out
        sync = float(SYNC_SECONDS)
        write_errors: dict[str, str] = {}

        def deliver() -> None:
            """Write what the tasks shipped since the last look, in the order it came."""
            for name, files, manifest in ray.get(mailbox.drain.remote()):
                try:
                    write_run_files(out / name, files, manifest)
                except ProtocolscopeError as err:
                    write_errors[name] = str(err)
                    print(f"protocolscope: warning: {name}: {err}", file=sys.stderr,
                          flush=True)

        try:
            while self._queue or self._pending:
                while self._queue and len(self._pending) < self._limit:
                    task, held, left = _claim(self._queue.pop(0))
                    yield from left
                    if task is None:
                        for lock in held:
                            lock.release()
                        continue
                    for run in task.runs:
                        files = read_run_files(run.out)
                        if files:
                            ray.get(mailbox.seed.remote(run.name, files))
                    ref = self._remote.options(
                        num_cpus=task.threads, max_retries=RAY_MAX_RETRIES).remote(
                        _remote_task(task, self._key), mailbox, sync)
                    self._pending[ref], self._locks[ref] = task, held
                ready, _ = ray.wait(list(self._pending), num_returns=1,
                                    timeout=min(sync, 1.0))
                deliver()
                for ref in ready:
                    task = self._pending.pop(ref)
                    try:
                        results = ray.get(ref)
                    except Exception as err:  # retries spent, or the cluster went away
                        results = [result_of(run.name, Path(run.out), "failed",
                                             f"Ray task failed: {err}") for run in task.runs]
                    deliver()  # the task's last push came in before it returned
                    for lock in self._locks.pop(ref):
                        lock.release()
                    for result in results:
                        mailbox.forget.remote(result.name)
                        if result.name in write_errors:
                            result = result_of(result.name, out / result.name, "failed",
                                               write_errors.pop(result.name))
                        yield result
        finally:
            self._close()

    def progress(self) -> dict[str, str]:
        states = {task.name: "pending" for task in getattr(self, "_queue", [])}
        states.update({task.name: "running" for task in getattr(self, "_pending", {}).values()})
        return states

    def cancel(self) -> None:
        if hasattr(self, "_ray"):
            self._close()

    def _close(self) -> None:
        ray = self._ray
        for ref in self._pending:  # the driver stops early (Ctrl-C, an error): so do its tasks
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - finished meanwhile, or the cluster is gone
                pass
        self._pending.clear()
        for held in self._locks.values():
            for lock in held:
                lock.release()
        self._locks.clear()
        if self._mailbox is not None and ray.is_initialized():
            try:
                ray.kill(self._mailbox)
            except Exception:  # noqa: BLE001 - the cluster may be gone already
                pass
        self._mailbox = None
        if self._started and ray.is_initialized():
            ray.shutdown()
        self._started = False
