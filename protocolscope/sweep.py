"""Sweeps: many training runs from one small TOML spec, on a process pool or on Ray.

A spec (docs/sweeps.md) has a ``[base]`` table of :class:`TrainConfig` fields and a
``[grid]`` table of lists; the sweep is the Cartesian product of the grid over the
base, less the runs an ``[[exclude]]`` table matches, plus the runs of each
``[[include]]`` table.  Every run gets a deterministic directory under the sweep
directory, named by its grid values (or the spec's ``name`` template).

:func:`run_sweep` validates every run's config before it starts any, skips the
finished runs, resumes the interrupted ones, reports a failing run without stopping
the others and finally writes ``summary.csv`` (one row per run) atomically.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import os
import re
import sys
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
                  "wall_s", "error")
RAY_MISSING = 'the ray backend needs Ray: pip install "protocolscope[ray]"'
#: TrainConfig field -> its TOML type ("int", "float", "str" or "bool"; None is never given)
FIELD_TYPES = {f.name: str(f.type).split(" | ")[0] for f in dataclasses.fields(TrainConfig)}
FIELD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
# ``preset`` is no field but a spec key: TrainConfig.from_dict applies it, fields win
FIELD_TYPES["preset"], FIELD_DEFAULTS["preset"] = "str", None
_UNSAFE = re.compile(r"[^A-Za-z0-9._,=+-]")
_ERROR_FILE = "error.txt"
_KINDS = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false"}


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
    """A config value as a spec writes it: ``true``, ``0.5``, ``2`` (for 2.0), ``dial``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else repr(value)
    if value is None:
        return "none"
    return str(value)


# --------------------------------------------------------------------- the spec


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate the TOML spec at ``path`` (every run's config is built)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ProtocolscopeError(f"cannot read sweep spec {path}: {err.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ProtocolscopeError(f"{path}: not a valid TOML file: {err}") from None
    return parse_spec(data, source=str(path), text=text)


def _check_keys(table: dict[str, Any], source: str, where: str) -> None:
    for key in table:
        require(key in FIELD_TYPES,
                f"{source}: unknown key {key!r} in {where} (not a TrainConfig field)")


def _coerce(key: str, value: Any, source: str, where: str) -> Any:
    kind = FIELD_TYPES[key]
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = {"bool": isinstance(value, bool), "str": isinstance(value, str),
          "int": number and isinstance(value, int), "float": number}[kind]
    require(ok, f"{source}: {where} {key} must be {_KINDS[kind]}, got {value!r}")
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
        except ProtocolscopeError as err:
            name = _run_name(template, {k: effective[k] for k in keys}, effective, source)
            raise ProtocolscopeError(f"{source}: run {name}: {err}") from None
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


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """Skip, resume or train one run of a sweep (in a worker process or a Ray task).

    Never raises: a failure is returned as ``status == "failed"`` with a one-line
    ``error``, and its traceback goes to ``error.txt`` in the run directory.  The result
    carries the run's metrics summary, read where the run's files are.
    """
    from protocolscope.train import train

    out = Path(task["out"])
    try:
        config = TrainConfig.from_dict(task["config"])
        action, error = plan_run(config, out)
        status = {"skip": "skipped", "fail": "failed"}.get(action, "done")
        if action not in ("skip", "fail"):
            train(config, out, resume=action == "resume", overwrite=action == "overwrite",
                  checkpoint_every=task["checkpoint_every"], quiet=True, progress=False,
                  tensorboard=task["tensorboard"])
            (out / _ERROR_FILE).unlink(missing_ok=True)
    except Exception as err:  # reported in the summary, never raised: the others go on
        status, error = "failed", str(err)
        if not isinstance(err, ProtocolscopeError):
            error = f"{type(err).__name__}: {err}"
        if out.is_dir():
            try:
                atomic_write_text(out / _ERROR_FILE, traceback.format_exc())
            except ProtocolscopeError:
                pass
    return {"name": task["name"], "status": status, "error": _one_line(error) if error else "",
            **metrics_summary(out)}


def _one_line(message: str) -> str:
    return " ".join(message.split()) or "unknown error"


def plan_run(config: TrainConfig, out: Path) -> tuple[str, str]:
    """(action, error) for a run directory: ``skip`` (finished), ``resume``, ``overwrite``
    (started but no checkpoint yet: nothing to keep), ``fresh`` or ``fail``."""
    from protocolscope.checkpoint import read_checkpoint_file
    from protocolscope.train import RUN_FILES

    ckpt = out / "checkpoint.pt"
    if not ckpt.exists():
        started = any((out / f).exists() for f in RUN_FILES)
        return ("overwrite" if started else "fresh"), ""
    try:
        data = read_checkpoint_file(ckpt)
        saved = TrainConfig.from_dict(json.loads(data["config"]))
    except (ProtocolscopeError, ValueError, TypeError) as err:
        return "fail", _one_line(str(err))
    changed = [f for f in FIELD_TYPES if f not in ("epochs", "preset")
               and getattr(saved, f) != getattr(config, f)]
    if changed:
        f = changed[0]
        return "fail", (f"{out} holds a run with a different config ({f}: saved "
                        f"{getattr(saved, f)!r}, spec {getattr(config, f)!r}); "
                        "move it away or change the spec")
    if int(data["epoch"]) == config.epochs:
        return "skip", ""
    return "resume", ""


def metrics_summary(out: Path) -> dict[str, Any]:
    from protocolscope.train import read_metrics

    path = out / "metrics.csv"
    try:
        rows = read_metrics(path) if path.is_file() else []
    except OSError:
        rows = []
    if not rows:
        return {"final_epoch": "", "final_test_normalised": "", "best_test_normalised": "",
                "wall_s": ""}
    return {"final_epoch": rows[-1]["epoch"],
            "final_test_normalised": f"{rows[-1]['test_normalised']:.6g}",
            "best_test_normalised": f"{max(r['test_normalised'] for r in rows):.6g}",
            "wall_s": f"{rows[-1]['wall_s']:.3f}"}


# ----------------------------------------------------------------- backends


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
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context)
    try:
        futures = {pool.submit(run_one, task): task for task in tasks}
        for future in as_completed(futures):
            try:
                result = future.result()
            except Exception as err:  # the worker process died (BrokenProcessPool) or similar
                result = _failed(futures[future], f"worker process failed: {err}")
            report(result)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _run_ray(tasks: list[dict[str, Any]], workers: int, workers_given: bool,
             address: str | None, report: Callable[[dict[str, Any]], None]) -> None:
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
    try:
        remote = ray.remote(run_one)
        queue, pending = list(tasks), {}
        limit = workers if workers_given or not address else len(tasks)
        while queue or pending:
            while queue and len(pending) < limit:
                task = queue.pop(0)
                ref = remote.options(num_cpus=task["config"]["threads"]).remote(task)
                pending[ref] = task
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                task = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as err:  # the task's worker died, or the cluster went away
                    result = _failed(task, f"Ray task failed: {err}")
                report(result)
    finally:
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
) -> SweepResult:
    """Run every run of ``spec`` under ``out_dir``; write ``out_dir/summary.csv``.

    Progress goes to stderr, one line per run (failures even when ``quiet``).
    """
    spec = spec if isinstance(spec, SweepSpec) else load_spec(spec)
    require(backend in BACKENDS, f"unknown backend {backend!r}; choose one of "
                                 f"{', '.join(BACKENDS)}")
    require(workers is None or (isinstance(workers, int) and workers > 0),
            f"workers must be a positive integer, got {workers!r}")
    require(isinstance(checkpoint_every, int) and checkpoint_every > 0,
            f"checkpoint_every must be a positive integer, got {checkpoint_every!r}")
    require(address is None or backend == "ray", "--address is for the ray backend")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ProtocolscopeError(RAY_MISSING) from None
    if tensorboard:
        from protocolscope.train import _summary_writer_class

        _summary_writer_class()  # fail now, not in every run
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
                      "checkpoint_every": checkpoint_every, "tensorboard": tensorboard})
    n_workers = workers or default_workers(spec)
    if backend == "local":
        n_workers = min(n_workers, max(1, len(tasks)))
    where = (f"Ray at {address}" if address else f"local Ray, {n_workers} CPUs") \
        if backend == "ray" else f"{n_workers} local workers"
    skipped = sum(r["status"] == "skipped" for r in results.values())
    say(f"{len(spec.runs)} runs in {out}: {skipped} finished (skipped), {resumed} to resume, "
        f"{len(tasks) - resumed} to start; {where}")

    start = time.perf_counter()
    done_count = [0]

    def report(result: dict[str, Any]) -> None:
        done_count[0] += 1
        results[result["name"]] = result
        head = f"[{done_count[0]}/{len(tasks)}]"
        if result["status"] == "failed":
            say(f"{head} FAILED {result['name']}: {result['error']}", always=True)
        else:
            say(f"{head} {result['status']} {result['name']}: epoch {result['final_epoch']}, "
                f"test normalised {result['final_test_normalised']} "
                f"(best {result['best_test_normalised']}), "
                f"{time.perf_counter() - start:.1f} s into the sweep")

    if tasks:
        if backend == "local":
            _run_local(tasks, n_workers, report)
        else:
            _run_ray(tasks, n_workers, workers is not None, address, report)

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
