"""Sweeps: many training runs from one small TOML spec, on a process pool or on Ray.

A spec (docs/sweeps.md) has a ``[base]`` table of :class:`TrainConfig` fields and a
``[grid]`` table of lists; the sweep is the Cartesian product of the grid over the
base, less the runs an ``[[exclude]]`` table matches, plus the runs of each
``[[include]]`` table.  Every run gets a deterministic directory under the sweep
directory, named by its grid values (or the spec's ``name`` template).

:func:`run_sweep` validates every run's config before it starts any, skips the
finished runs, resumes the interrupted ones, reports a failing run without stopping
the others and finally writes ``summary.csv`` (one row per run) atomically.  A run
whose directory another live process holds (:mod:`protocolscope.rundir`) is reported
``held`` and left alone.  Local workers stop when the driver dies, by any signal
(:func:`_worker_init`), after checkpointing the run they train.

On Ray every run comes home: a task trains in a scratch directory of its node and
ships the run's files to a mailbox actor on the driver's node as they change; the
driver writes them into its own run directories.  A task whose worker or node dies is
retried by Ray from the last checkpoint that reached the driver (:func:`_run_ray`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import math
import os
import re
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocolscope import rundir
from protocolscope.config import TrainConfig
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.storage import atomic_write_text

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

BACKENDS = ("local", "ray")
SPEC_KEYS = ("name", "description", "base", "grid", "exclude", "include")
SUMMARY_FIELDS = ("status", "final_epoch", "final_test_normalised", "best_test_normalised",
                  "best_pt_epoch", "best_pt_test_normalised", "wall_s", "error")
RAY_MISSING = 'the ray backend needs Ray: pip install "protocolscope[ray]"'
#: TrainConfig field -> its TOML type ("int", "float", "str", "bool" or "dict", a table
#: such as ``game_params = {n_objects = 8}``; None is never given)
FIELD_TYPES = {f.name: str(f.type).split(" | ")[0].split("[")[0]
               for f in dataclasses.fields(TrainConfig)}
FIELD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
# ``preset`` is no field but a spec key: TrainConfig.from_dict applies it, fields win
FIELD_TYPES["preset"], FIELD_DEFAULTS["preset"] = "str", None
_UNSAFE = re.compile(r"[^A-Za-z0-9._,=+-]")
_ERROR_FILE = "error.txt"
_KINDS = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false",
          "dict": "a table"}


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its directory name, its grid values and its config."""

    name: str
    values: dict[str, Any]
    config: TrainConfig


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated spec: ``keys`` are the grid (and include) keys, in file order."""

    source: str
    keys: tuple[str, ...]
    runs: tuple[SweepRun, ...]
    text: str = ""


@dataclass
class SweepResult:
    spec: SweepSpec
    out_dir: Path
    rows: list[dict[str, Any]]
    summary_path: Path

    def count(self, status: str) -> int:
        return sum(row["status"] == status for row in self.rows)


def format_value(value: Any) -> str:
    """A config value as a spec writes it: ``true``, ``0.5``, ``2`` (for 2.0), ``dial``;
    a table as ``key=value`` pairs joined by ``+``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else repr(value)
    if value is None:
        return "none"
    if isinstance(value, dict):  # game_params: n_objects=8, or a=1+b=2 for two options
        return "+".join(f"{k}={format_value(v)}" for k, v in value.items())
    return str(value)


# --------------------------------------------------------------------- the spec


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate the TOML spec at ``path`` (every run's config is built)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ProtocolscopeError(f"cannot read sweep spec {path}: {err.strerror}") from None
    except UnicodeDecodeError:
        raise ProtocolscopeError(f"{path}: not a valid TOML file (not UTF-8 text)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ProtocolscopeError(f"{path}: not a valid TOML file: {err}") from None
    require(data, f"{path}: the sweep spec is empty (docs/sweeps.md gives its tables)")
    return parse_spec(data, source=str(path), text=text)


def _check_keys(table: dict[str, Any], source: str, where: str) -> None:
    for key in table:
        require(key in FIELD_TYPES,
                f"{source}: unknown key {key!r} in {where} (not a TrainConfig field)")


def _coerce(key: str, value: Any, source: str, where: str) -> Any:
    kind = FIELD_TYPES[key]
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = {"bool": isinstance(value, bool), "str": isinstance(value, str),
          "int": number and isinstance(value, int), "float": number,
          "dict": isinstance(value, dict)}[kind]
    require(ok, f"{source}: {where} {key} must be {_KINDS[kind]}, got {value!r}")
    # TOML has nan and inf literals; no field means anything by them (an exclude with nan
    # would also match nothing, since nan != nan)
    require(kind != "float" or math.isfinite(value),
            f"{source}: {where} {key} must be a finite number, got {value!r}")
    return float(value) if kind == "float" else value


def _table(data: dict[str, Any], key: str, source: str) -> dict[str, Any]:
    table = data.get(key, {})
    require(isinstance(table, dict), f"{source}: {key} must be a table ([{key}])")
    _check_keys(table, source, f"[{key}]")
    return table


def _tables(data: dict[str, Any], key: str, source: str) -> list[dict[str, Any]]:
    tables = data.get(key, [])
    require(isinstance(tables, list) and all(isinstance(t, dict) for t in tables),
            f"{source}: {key} must be an array of tables ([[{key}]])")
    for i, table in enumerate(tables, 1):
        _check_keys(table, source, f"[[{key}]] #{i}")
        require(table, f"{source}: [[{key}]] #{i} is empty")
    return tables


def _choices(table: dict[str, Any], source: str, where: str,
             lists_only: bool = False) -> dict[str, list[Any]]:
    """{key: [values]} of a grid-like table; a scalar stands for a one-value list."""
    out = {}
    for key, value in table.items():
        if lists_only:
            require(isinstance(value, list) and value,
                    f"{source}: {where} {key} must be a non-empty list, got {value!r}")
        values = value if isinstance(value, list) else [value]
        require(values, f"{source}: {where} {key} is an empty list")
        out[key] = [_coerce(key, v, source, where) for v in values]
    return out


def _product(choices: dict[str, list[Any]]) -> list[dict[str, Any]]:
    keys = list(choices)
    return [dict(zip(keys, combo, strict=True))
            for combo in itertools.product(*(choices[k] for k in keys))]


def parse_spec(data: dict[str, Any], source: str = "<spec>", text: str = "") -> SweepSpec:
    """Validate a spec already read from TOML; see the module docstring and docs/sweeps.md."""
    for key in data:
        require(key in SPEC_KEYS,
                f"{source}: unknown key {key!r} (a sweep spec has {', '.join(SPEC_KEYS)})")
    template = data.get("name")
    require(template is None or isinstance(template, str),
            f"{source}: name must be a string template such as \"{{method}}_s{{seed}}\"")
    require(isinstance(data.get("description", ""), str), f"{source}: description must be text")
    base = {k: _coerce(k, v, source, "[base]") for k, v in _table(data, "base", source).items()}
    grid = _choices(_table(data, "grid", source), source, "[grid]", lists_only=True)
    excludes = [_choices(t, source, f"[[exclude]] #{i}")
                for i, t in enumerate(_tables(data, "exclude", source), 1)]
    includes = [_choices(t, source, f"[[include]] #{i}")
                for i, t in enumerate(_tables(data, "include", source), 1)]

    keys = list(grid)
    for inc in includes:
        keys += [k for k in inc if k not in keys]
    defaults = {**FIELD_DEFAULTS, **base}
    points = _product(grid)
    for i, exc in enumerate(excludes, 1):
        kept = [p for p in points
                if not all({**defaults, **p}[k] in vals for k, vals in exc.items())]
        require(len(kept) < len(points), f"{source}: [[exclude]] #{i} matches no run")
        points = kept
    for inc in includes:
        points += _product(inc)
    require(points, f"{source}: the sweep has no runs")

    runs, seen = [], {}
    for point in points:
        effective = {**defaults, **point}
        try:
            config = TrainConfig.from_dict({**base, **point})
        except ProtocolscopeError as err:  # a spec of one run is its [base]: no "run run"
            if not point:
                raise ProtocolscopeError(f"{source}: [base] {err}") from None
            name = _run_name(template, {k: effective[k] for k in keys}, effective, source)
            raise ProtocolscopeError(f"{source}: run {name!r}: {err}") from None
        resolved = {**config.to_dict(), "preset": effective["preset"]}  # sigma resolved
        values = {k: resolved[k] for k in keys}
        name = _run_name(template, values, resolved, source)
        require(name not in seen,
                f"{source}: two runs share the directory name {name!r} "
                f"({seen.get(name)} and {values}); give them a distinct `name` template")
        seen[name] = values
        runs.append(SweepRun(name=name, values=values, config=config))
    return SweepSpec(source=source, keys=tuple(keys), runs=tuple(runs), text=text)


def _run_name(template: str | None, values: dict[str, Any], effective: dict[str, Any],
              source: str) -> str:
    if template is None:
        raw = ",".join(f"{k}={format_value(v)}" for k, v in values.items()) or "run"
    else:
        try:
            raw = template.format_map(effective)
        except KeyError as err:
            raise ProtocolscopeError(
                f"{source}: name template {template!r}: unknown field {err.args[0]!r}"
            ) from None
        except (ValueError, IndexError, AttributeError) as err:
            raise ProtocolscopeError(f"{source}: name template {template!r}: {err}") from None
    name = _UNSAFE.sub("_", raw)
    require(name.strip(".") != "", f"{source}: name template {template!r} gives {name!r}")
    require(len(name) <= 200, f"{source}: run directory name {name[:40]}... is over "
                              "200 characters; set a shorter `name` template")
    return name


# ------------------------------------------------------------------ one run


def _guarded(work: Callable[[], tuple[str, list[str]]],
             outs: list[Path]) -> tuple[str, list[str]]:
    """Run ``work`` (it trains and returns a status and one error per run, "" for none)
    so that nothing is raised: a run directory another live process holds is
    ``held``, a stop request ``stopped``, anything else ``failed`` with its traceback in
    each run's ``error.txt``.  A worker whose stop signal came in meanwhile exits."""
    from protocolscope.rundir import RunDirHeld
    from protocolscope.train import TrainingStopped

    try:
        status, errors = work()
    except RunDirHeld as err:  # another process trains it: not a failure of this run
        status, errors = "held", [str(err)] * len(outs)
    except TrainingStopped as err:  # a signal asked this worker to stop: checkpointed
        if _exit_status is not None:
            os._exit(_exit_status)
        status, errors = "stopped", [str(err)] * len(outs)
    except Exception as err:  # reported in the summary, never raised: the others go on
        message = str(err) if isinstance(err, ProtocolscopeError) else \
            f"{type(err).__name__}: {err}"
        status, errors = "failed", [message] * len(outs)
        for out in outs:
            if out.is_dir():
                try:
                    atomic_write_text(out / _ERROR_FILE, traceback.format_exc())
                except ProtocolscopeError:
                    pass
    if _exit_status is not None:  # a stop signal came in while this run finished
        os._exit(_exit_status)
    return status, errors


def _run_result(task: dict[str, Any], status: str, error: str) -> dict[str, Any]:
    """A run's line of the sweep: a finished run with an error (it diverged) failed."""
    return {"name": task["name"], "status": "failed" if (status == "done" and error) else status,
            "error": _one_line(error) if error else "", **metrics_summary(Path(task["out"]))}


def _train_options(task: dict[str, Any]) -> dict[str, Any]:
    return dict(checkpoint_every=task["checkpoint_every"], quiet=True, progress=False,
                tensorboard=task["tensorboard"],
                checkpoint_seconds=task.get("checkpoint_seconds", 120.0),
                force=task.get("force", False))


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """Skip, resume or train one run of a sweep (in a worker process or a Ray task).

    Never raises (:func:`_guarded`).  The result carries the run's metrics summary, read
    where the run's files are.
    """
    from protocolscope.train import train

    out = Path(task["out"])

    def work() -> tuple[str, list[str]]:
        config = TrainConfig.from_dict(task["config"])
        action, error = plan_run(config, out)
        if action in ("skip", "fail"):
            return {"skip": "skipped", "fail": "failed"}[action], [error]
        train(config, out, resume=action == "resume", overwrite=action == "overwrite",
              **_train_options(task))
        (out / _ERROR_FILE).unlink(missing_ok=True)
        return "done", [""]

    status, errors = _guarded(work, [out])
    return _run_result(task, status, errors[0])


def run_population(task: dict[str, Any]) -> list[dict[str, Any]]:
    """Train the runs of ``task["members"]`` (one config, several seeds) as one population
    (docs/population.md); a result per member, as :func:`run_one` gives.

    Members that are not all in one state (some finished, some to resume from other
    epochs) are run one by one instead.  A member that diverges is reported as failed;
    the others finish.
    """
    from protocolscope.train import train_population

    members = task["members"]
    outs = [Path(m["out"]) for m in members]
    try:
        configs = [TrainConfig.from_dict(m["config"]) for m in members]
        plans = [plan_run(c, o)[0] for c, o in zip(configs, outs, strict=True)]
        starts = {"fresh", "overwrite"}
        same_state = set(plans) <= starts or (
            set(plans) == {"resume"} and len({_checkpoint_epoch(o) for o in outs}) == 1)
    except Exception:  # noqa: BLE001 - run_one reports whatever this was, per member
        same_state = False
    if not same_state:
        return [run_one(m) for m in members]

    def work() -> tuple[str, list[str]]:
        results = train_population(
            configs[0], [c.seed for c in configs], out_dirs=outs,
            resume=plans[0] == "resume", overwrite="overwrite" in plans,
            **_train_options(members[0]))
        for out in outs:
            (out / _ERROR_FILE).unlink(missing_ok=True)
        return "done", [r.extra.get("diverged", "") for r in results]

    status, errors = _guarded(work, outs)
    return [_run_result(m, status, e) for m, e in zip(members, errors, strict=True)]


def run_task(task: dict[str, Any]) -> list[dict[str, Any]]:
    """One task of a sweep: a population (``"members"``) or a single run."""
    return run_population(task) if "members" in task else [run_one(task)]


def _checkpoint_epoch(out: Path) -> int | None:
    from protocolscope.checkpoint import read_checkpoint_file

    try:
        return int(read_checkpoint_file(out / rundir.CHECKPOINT_FILE)["epoch"])
    except (ProtocolscopeError, KeyError, TypeError, ValueError):
        return None


def group_populations(tasks: list[dict[str, Any]], workers: int) -> list[dict[str, Any]]:
    """Tasks whose configs differ only in the seed become one population task each, in
    the order of their first run; a group is split in halves while there are fewer tasks
    than ``workers`` (an idle worker is worth more than a bigger population)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for task in tasks:
        key = json.dumps({k: v for k, v in task["config"].items() if k != "seed"},
                         sort_keys=True)
        groups.setdefault(key, []).append(task)
    chunks = list(groups.values())
    while len(chunks) < workers and any(len(c) > 1 for c in chunks):
        big = max(range(len(chunks)), key=lambda i: len(chunks[i]))
        half = (len(chunks[big]) + 1) // 2
        chunks[big:big + 1] = [chunks[big][:half], chunks[big][half:]]
    return [c[0] if len(c) == 1 else {"name": "+".join(t["name"] for t in c), "members": c}
            for c in chunks]


def _task_runs(task: dict[str, Any]) -> list[dict[str, Any]]:
    return task.get("members", [task])


def _one_line(message: str) -> str:
    return " ".join(message.split()) or "unknown error"


def plan_run(config: TrainConfig, out: Path) -> tuple[str, str]:
    """(action, error) for a run directory: :func:`protocolscope.rundir.plan`."""
    from protocolscope.rundir import plan

    return plan(config, out)


def metrics_summary(out: Path) -> dict[str, Any]:
    from protocolscope.rundir import METRICS_FILE, read_metrics

    path = out / METRICS_FILE
    try:
        rows = read_metrics(path) if path.is_file() else []
    except OSError:
        rows = []
    if not rows:
        return {"final_epoch": "", "final_test_normalised": "", "best_test_normalised": "",
                "best_pt_epoch": "", "best_pt_test_normalised": "", "wall_s": ""}
    # best.pt's row: the first best validation (train.py keeps the first of equals); its
    # test figure is the honest one, where best_test_normalised selects on test
    valid = [r for r in rows if "valid_normalised" in r]
    best = max(valid, key=lambda r: r["valid_normalised"]) if valid else None
    return {"final_epoch": rows[-1]["epoch"],
            "final_test_normalised": f"{rows[-1]['test_normalised']:.6g}",
            "best_test_normalised": f"{max(r['test_normalised'] for r in rows):.6g}",
            "best_pt_epoch": best["epoch"] if best else "",
            "best_pt_test_normalised": f"{best['test_normalised']:.6g}" if best else "",
            "wall_s": f"{rows[-1]['wall_s']:.3f}"}


# ----------------------------------------------------------------- backends

#: Linux prctl option: the signal a process gets when its parent dies
PR_SET_PDEATHSIG = 1
#: seconds a signalled worker may take to finish its epoch and checkpoint
STOP_GRACE_S = 10.0
#: seconds between two looks of a worker's watchdog at the driver
WATCH_INTERVAL_S = 1.0
_exit_status: int | None = None  # set in a worker by a stop signal: exit with it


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
    two.  (3) SIGTERM (and SIGINT: Ctrl-C reaches the workers too) asks the run to
    checkpoint its current epoch (:func:`protocolscope.train.request_stop`), then the
    worker exits; an idle worker exits at once.  Rerunning the sweep resumes the runs.
    """
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _worker_signal)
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
    os.kill(os.getpid(), signal.SIGTERM)  # the handler below, in the main thread


def _worker_signal(signum: int, frame: Any) -> None:
    global _exit_status
    from protocolscope.train import is_training, request_stop

    _exit_status = 128 + signum
    if not is_training():
        os._exit(_exit_status)  # nothing to save: between runs, or before the loop
    request_stop()  # run_one exits once the run has checkpointed
    # an epoch takes milliseconds to seconds; never outlive the driver by much more
    timer = threading.Timer(STOP_GRACE_S, os._exit, args=(_exit_status,))
    timer.daemon = True
    timer.start()


def _run_local(tasks: list[dict[str, Any]], workers: int,
               report: Callable[[dict[str, Any]], None]) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # Never fork this process (it may hold torch's threads): "forkserver" forks fresh workers
    # from a clean server that imported torch once; "spawn" where there is no forkserver.
    if sys.platform.startswith("linux"):
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(["protocolscope.sweep", "protocolscope.train"])
    else:  # macOS and Windows: spawn, their safe default
        context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context,
                               initializer=_worker_init, initargs=(os.getpid(),))
    try:
        futures = {pool.submit(run_task, task): task for task in tasks}
        for future in as_completed(futures):
            try:
                results = future.result()
            except Exception as err:  # the worker process died (BrokenProcessPool) or similar
                results = [_failed(run, f"worker process failed: {err}")
                           for run in _task_runs(futures[future])]
            for result in results:
                report(result)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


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
    from protocolscope.storage import atomic_write_bytes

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
    after every checkpoint (:data:`protocolscope.train.checkpoint_hooks`: every member's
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
            print(f"protocolscope: warning: shipping run files failed: {_one_line(str(err))}",
                  file=sys.stderr, flush=True)

    def ship(self, checkpoints: bool, final: bool = False) -> None:
        import ray

        from protocolscope.train import is_training, request_stop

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


def run_task_remote(task: dict[str, Any], mailbox: Any, sync_seconds: float
                    ) -> list[dict[str, Any]]:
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

    from protocolscope.train import checkpoint_hooks

    runs = _task_runs(task)
    root = Path(os.environ.get(SCRATCH_ENV) or _temp_dir()) / f"protocolscope-{runs[0]['key']}"
    try:
        node = ray.get_runtime_context().get_node_id()
    except Exception:  # noqa: BLE001 - only for worker.json
        node = None
    _clear_dead_attempts(root)
    shipped = []
    for run in runs:
        local = root / run["name"]
        shutil.rmtree(local, ignore_errors=True)
        local.mkdir(parents=True, exist_ok=True)
        attempt, files = ray.get(mailbox.pull.remote(run["name"]))
        write_run_files(local, files)
        atomic_write_text(root / f"{run['name']}.worker.json", json.dumps(
            {"pid": os.getpid(), "host": socket.gethostname(), "node": node,
             "attempt": attempt, "run": run["name"]}) + "\n")
        run["out"] = str(local)
        shipped.append((run["name"], attempt, local))
    shipper = _Shipper(mailbox, shipped, sync_seconds)
    shipper.start()
    checkpoint_hooks.append(shipper.after_checkpoint)
    try:
        results = run_task(task)
    finally:
        checkpoint_hooks.remove(shipper.after_checkpoint)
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


def _remote_task(task: dict[str, Any], key: str) -> dict[str, Any]:
    """A task as a Ray worker gets it: no driver path in it (``out`` is set there), the
    sweep's scratch key in every run."""
    def strip(run: dict[str, Any]) -> dict[str, Any]:
        return {**run, "out": "", "key": key}

    if "members" in task:
        return {**task, "members": [strip(m) for m in task["members"]]}
    return strip(task)


def _sweep_key(out: Path) -> str:
    import hashlib
    import socket

    text = f"{socket.gethostname()}:{out.absolute()}"
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def _claim(task: dict[str, Any], report: Callable[[dict[str, Any]], None]
           ) -> tuple[dict[str, Any] | None, list[Any]]:
    """Lock the run directories of ``task`` on the driver; a run another process holds is
    reported ``held`` and left out.  Returns (the task of the rest or None, the locks)."""
    from protocolscope.rundir import RunDirHeld, lock_run_dir

    kept, locks = [], []
    for run in _task_runs(task):
        out = Path(run["out"])
        try:
            try:
                out.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                raise ProtocolscopeError(f"cannot create output directory {out}: "
                                         f"{err.strerror}") from None
            locks.append(lock_run_dir(out))
            kept.append(run)
        except RunDirHeld as err:
            report({"name": run["name"], "status": "held", "error": _one_line(str(err)),
                    **metrics_summary(out)})
        except ProtocolscopeError as err:
            report(_failed(run, str(err)))
    if not kept:
        return None, locks
    if len(kept) == 1:
        return kept[0], locks
    return {"name": "+".join(r["name"] for r in kept), "members": kept}, locks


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


def _run_ray(tasks: list[dict[str, Any]], workers: int, workers_given: bool,
             address: str | None, report: Callable[[dict[str, Any]], None],
             out: Path) -> None:
    """Run ``tasks`` as Ray tasks whose files come home to ``out`` (docs/sweeps.md).

    Per task: lock its run directories here (a run another process holds is ``held``),
    ``seed`` the :class:`RunMailbox` with their files, send the task
    (:func:`run_task_remote`, ``max_retries`` :data:`RAY_MAX_RETRIES`); about every
    second write what the tasks shipped (:func:`write_run_files`); when a task is done,
    write its last files, then report it.  Ray retries a task whose worker or node died;
    the retry pulls the mailbox's copy, so it resumes from the last checkpoint that
    reached the driver.
    """
    try:
        import ray
    except ImportError:
        raise ProtocolscopeError(RAY_MISSING) from None
    started = not ray.is_initialized()  # a caller's ray.init() is used as it is
    if started:
        try:
            if address:
                ray.init(address=address)
            else:
                ray.init(num_cpus=workers, include_dashboard=False)
        except Exception as err:
            where = f" at {address}" if address else ""
            raise ProtocolscopeError(f"cannot start Ray{where}: {_one_line(str(err))}") from None
    mailbox = None
    locks: dict[Any, list[Any]] = {}
    pending: dict[Any, dict[str, Any]] = {}
    try:
        mailbox = _mailbox_actor(ray)
        remote = ray.remote(run_task_remote)
        key = _sweep_key(out)
        sync = float(SYNC_SECONDS)
        queue = list(tasks)
        limit = workers if workers_given or not address else len(tasks)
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

        while queue or pending:
            while queue and len(pending) < limit:
                task, held = _claim(queue.pop(0), report)
                if task is None:
                    for lock in held:
                        lock.release()
                    continue
                for run in _task_runs(task):
                    files = read_run_files(run["out"])
                    if files:
                        ray.get(mailbox.seed.remote(run["name"], files))
                threads = _task_runs(task)[0]["config"]["threads"]
                ref = remote.options(num_cpus=threads, max_retries=RAY_MAX_RETRIES).remote(
                    _remote_task(task, key), mailbox, sync)
                pending[ref], locks[ref] = task, held
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=min(sync, 1.0))
            deliver()
            for ref in ready:
                task = pending.pop(ref)
                try:
                    results = ray.get(ref)
                except Exception as err:  # retries spent, or the cluster went away
                    results = [_failed(run, f"Ray task failed: {err}")
                               for run in _task_runs(task)]
                deliver()  # the task's last push came in before it returned
                for lock in locks.pop(ref):
                    lock.release()
                for result in results:
                    mailbox.forget.remote(result["name"])
                    if result["name"] in write_errors:
                        result = _failed({"name": result["name"], "out": str(
                            out / result["name"])}, write_errors.pop(result["name"]))
                    report(result)
    finally:
        for ref in pending:  # the driver stops early (Ctrl-C, an error): so do its tasks
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - finished meanwhile, or the cluster is gone
                pass
        for held in locks.values():
            for lock in held:
                lock.release()
        if mailbox is not None and ray.is_initialized():
            try:
                ray.kill(mailbox)
            except Exception:  # noqa: BLE001 - the cluster may be gone already
                pass
        if started:
            ray.shutdown()


def _failed(task: dict[str, Any], message: str) -> dict[str, Any]:
    """A run whose worker died: its summary is read here, where the sweep runs."""
    return {"name": task["name"], "status": "failed", "error": _one_line(message),
            **metrics_summary(Path(task["out"]))}


# ---------------------------------------------------------------- the sweep


def default_workers(spec: SweepSpec) -> int:
    """One run per core: ``os.cpu_count() // threads`` (at least 1)."""
    threads = max(run.config.threads for run in spec.runs)
    return max(1, (os.cpu_count() or 1) // threads)


def run_sweep(
    spec: SweepSpec | str | Path,
    out_dir: str | Path,
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    checkpoint_every: int = 1000,
    tensorboard: bool = False,
    quiet: bool = False,
    checkpoint_seconds: float = 120.0,
    force: bool = False,
    population: bool = True,
) -> SweepResult:
    """Run every run of ``spec`` under ``out_dir``; write ``out_dir/summary.csv``.

    Progress goes to stderr, one line per run (failures and held runs even when
    ``quiet``).  ``checkpoint_every``, ``checkpoint_seconds``, ``tensorboard`` and
    ``force`` are passed to every run's :func:`protocolscope.train.train`.
    ``population``: runs that differ only in their seed train as one population per
    worker (:func:`group_populations`, docs/population.md); False: one run per worker.
    """
    spec = spec if isinstance(spec, SweepSpec) else load_spec(spec)
    require(backend in BACKENDS, f"unknown backend {backend!r}; choose one of "
                                 f"{', '.join(BACKENDS)}")
    require(workers is None or (isinstance(workers, int) and workers > 0),
            f"workers must be a positive integer, got {workers!r}")
    require(isinstance(checkpoint_every, int) and checkpoint_every > 0,
            f"checkpoint_every must be a positive integer, got {checkpoint_every!r}")
    require(isinstance(checkpoint_seconds, (int, float))
            and not isinstance(checkpoint_seconds, bool)
            and math.isfinite(checkpoint_seconds) and checkpoint_seconds > 0,
            f"checkpoint_seconds must be a finite number > 0, got {checkpoint_seconds!r}")
    require(address is None or backend == "ray", "--address is for the ray backend")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ProtocolscopeError(RAY_MISSING) from None
    if tensorboard:
        from protocolscope.rundir import summary_writer_class

        summary_writer_class()  # fail now, not in every run
    out = Path(out_dir)
    require(not out.exists() or out.is_dir(), f"sweep directory {out} is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ProtocolscopeError(f"cannot create sweep directory {out}: {err.strerror}") from None
    if spec.text:
        atomic_write_text(out / "spec.toml", spec.text)

    def say(line: str, always: bool = False) -> None:
        if always or not quiet:
            print(f"sweep: {line}", file=sys.stderr, flush=True)

    # Runs seen finished here are skipped without a task; every other run's worker plans
    # it again where its files are (a Ray cluster may see a directory this machine doesn't).
    results: dict[str, dict[str, Any]] = {}
    tasks, resumed = [], 0
    for run in spec.runs:
        action, _ = plan_run(run.config, out / run.name)
        if action == "skip":
            results[run.name] = {"name": run.name, "status": "skipped", "error": "",
                                 **metrics_summary(out / run.name)}
            continue
        resumed += action == "resume"
        tasks.append({"name": run.name, "config": run.config.to_dict(),
                      "out": str((out / run.name).absolute()),
                      "checkpoint_every": checkpoint_every, "tensorboard": tensorboard,
                      "checkpoint_seconds": float(checkpoint_seconds), "force": force})
    n_workers = workers or default_workers(spec)
    n_runs = len(tasks)
    if population:
        tasks = group_populations(tasks, n_workers)
    if backend == "local":
        n_workers = min(n_workers, max(1, len(tasks)))
    where = (f"Ray at {address}" if address else f"local Ray, {n_workers} CPUs") \
        if backend == "ray" else f"{n_workers} local workers"
    skipped = sum(r["status"] == "skipped" for r in results.values())
    pops = sum("members" in t for t in tasks)
    grouped = f", as {pops} populations and {len(tasks) - pops} single runs" if pops else ""
    say(f"{len(spec.runs)} runs in {out}: {skipped} finished (skipped), {resumed} to resume, "
        f"{n_runs - resumed} to start{grouped}; {where}")

    start = time.perf_counter()
    done_count = [0]

    def report(result: dict[str, Any]) -> None:
        done_count[0] += 1
        results[result["name"]] = result
        head = f"[{done_count[0]}/{n_runs}]"
        if result["status"] == "failed":
            say(f"{head} FAILED {result['name']}: {result['error']}", always=True)
        elif result["status"] in ("held", "stopped"):
            say(f"{head} {result['status']} {result['name']}: {result['error']}", always=True)
        else:
            say(f"{head} {result['status']} {result['name']}: epoch {result['final_epoch']}, "
                f"test normalised {result['final_test_normalised']} "
                f"(best {result['best_test_normalised']}), "
                f"{time.perf_counter() - start:.1f} s into the sweep")

    if tasks:
        if backend == "local":
            _run_local(tasks, n_workers, report)
        else:
            _run_ray(tasks, n_workers, workers is not None, address, report, out)

    rows = []
    for run in spec.runs:
        result = results[run.name]
        rows.append({"run": run.name, **{k: format_value(v) for k, v in run.values.items()},
                     **{k: result.get(k, "") for k in SUMMARY_FIELDS}})
    summary = out / "summary.csv"
    atomic_write_text(summary, _csv_text(rows, ("run", *spec.keys, *SUMMARY_FIELDS)))
    return SweepResult(spec=spec, out_dir=out, rows=rows, summary_path=summary)


def _csv_text(rows: Iterable[dict[str, Any]], fields: tuple[str, ...]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()
