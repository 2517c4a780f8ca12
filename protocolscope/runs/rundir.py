"""The run directory: its format, and who may write it (docs/rundir.md).

This module owns every file of a run directory: creating, refusing and resuming one
(:func:`open_run_dir`, :func:`plan` for a sweep), the config check of a resume, the
``run.json`` record of every sitting (:func:`start_files`), ``metrics.csv``
(:func:`read_metrics`, :func:`append_metrics`), the checkpoint, ``best.pt`` and
snapshot paths, and the TensorBoard sink.  The training loop, the sweeps, ``plot``
and the analysis scripts call it instead of knowing the file names.

A live process that trains, resumes or overwrites a run directory holds its lock,
``DIR/.lock``: an exclusive ``fcntl.flock`` on that file.  A second process that tries
gets one line naming the holder (:class:`RunDirHeld`); a sweep reports that run as
``held`` and goes on.

Why flock and not a pid file: the kernel drops a flock when the process that holds
it dies, by any signal, SIGKILL included, so a lock left by a killed process is
never stale: the next process simply takes it, and no pid or boot id has to be
checked (and a reused pid can never look alive).  The file itself stays, holding
the last holder's pid, host and start time for the message; it is never deleted,
because deleting a lock file races with a process that has just opened it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import socket
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from protocolscope.config import TrainConfig, config_fields
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.runs.storage import append_line, atomic_write_text, reason

LOCK_FILE = ".lock"

if sys.platform != "win32":
    import fcntl
else:  # pragma: no cover - no flock on Windows: the lock is a no-op there
    fcntl = None


class RunDirHeld(ProtocolscopeError):
    """Another live process holds the run directory's lock."""


class RunLock:
    """The held lock of one run directory; :meth:`release` (or ``with``) gives it back."""

    def __init__(self, directory: Path, fd: int | None) -> None:
        self.directory, self._fd = directory, fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the last descriptor drops the flock
            self._fd = None

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _holder(text: str) -> str:
    """'pid 123 on host h since T' from a lock file's contents (or a vaguer phrase)."""
    try:
        info = json.loads(text)
        return f"pid {int(info['pid'])} on {info['host']} since {info['since']}"
    except (ValueError, TypeError, KeyError):
        return "another process"


def lock_run_dir(directory: str | Path) -> RunLock:
    """Take ``directory``'s lock (the directory must exist) or raise :class:`RunDirHeld`."""
    directory = Path(directory)
    path = directory / LOCK_FILE
    if fcntl is None:  # pragma: no cover
        return RunLock(directory, None)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as err:
        raise ProtocolscopeError(f"cannot write {path}: {reason(err)}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            text = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        except OSError:
            text = ""
        os.close(fd)
        raise RunDirHeld(f"{directory} is in use by {_holder(text)} (its lock {path} is "
                         "held); wait for it to finish or stop it first") from None
    except OSError as err:  # a filesystem without locks
        os.close(fd)
        raise ProtocolscopeError(f"cannot lock {path}: {reason(err)}") from None
    info = {"pid": os.getpid(), "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    try:  # only for the message a second process prints; the flock is the lock
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
    except OSError:
        pass
    return RunLock(directory, fd)


# ----------------------------------------------------------------- the format (docs/rundir.md)

CONFIG_FILE = "config.json"
RECORD_FILE = "run.json"
METRICS_FILE = "metrics.csv"
CHECKPOINT_FILE = "checkpoint.pt"
BEST_FILE = "best.pt"
SNAPSHOT_DIR = "snapshots"
TENSORBOARD_DIR = "tensorboard"
#: a directory with any of these holds a run
RUN_FILES = (CHECKPOINT_FILE, METRICS_FILE, CONFIG_FILE)
#: every row has these; a metrics.csv from before validation has only these
REQUIRED_METRICS = ("epoch", "wall_s", "train_reward", "test_reward", "test_normalised", "loss")
#: empty in a row without validation (``valid_episodes = 0``), absent from older files
OPTIONAL_METRICS = ("valid_reward", "valid_normalised")
METRICS_FIELDS = REQUIRED_METRICS + OPTIONAL_METRICS
#: what ``run.json`` keeps of every sitting of a run (its ``segments``, oldest first)
SEGMENT_FIELDS = ("version", "git_revision", "command", "torch", "cpu", "started_at",
                  "resumed_from_epoch")


def member_dir(out_dir: str | Path, seed: int) -> Path:
    """The run directory of the member of seed ``seed`` of a population in ``out_dir``."""
    return Path(out_dir) / f"seed-{seed}"


def init_checkpoint(path: str | Path, seed: int) -> Path:
    """The checkpoint the run of seed ``seed`` starts from (``init_from``): ``path`` itself,
    or, where ``path`` is a population's directory, its member of the same seed."""
    path = Path(path)
    if not path.is_dir():
        return path
    member = member_dir(path, seed) / CHECKPOINT_FILE
    require(member.is_file(), f"{path}: a directory to start from must hold "
                              f"seed-{seed}/{CHECKPOINT_FILE} (the layout of train --seeds) "
                              f"for seed {seed}")
    return member


def snapshot_path(directory: Path, epoch: int) -> Path:
    """``DIR/snapshots/epoch<NNNNNNN>.pt``, its folder created."""
    folder = Path(directory) / SNAPSHOT_DIR
    try:
        folder.mkdir(exist_ok=True)
    except OSError as err:
        raise ProtocolscopeError(f"cannot create {folder}: {reason(err)}") from None
    return folder / f"epoch{epoch:07d}.pt"


def is_run(path: Path) -> bool:
    """Whether ``path`` is a run directory that can be read (metrics.csv and config.json)."""
    return (path / METRICS_FILE).is_file() and (path / CONFIG_FILE).is_file()


def expand_run_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Run directories: each path itself, or a sweep directory's run subdirectories."""
    out = []
    for path in map(Path, paths):
        if is_run(path):
            out.append(path)
            continue
        require(path.is_dir(), f"{path}: {'not a' if path.exists() else 'no such'} run or "
                               "sweep directory")
        runs = sorted(p for p in path.iterdir() if p.is_dir() and is_run(p))
        require(runs, f"{path}: not a run directory (no metrics.csv and config.json) "
                      "and no run directories in it")
        out.extend(runs)
    require(out, "no run directories given")
    return out


def read_config(directory: str | Path) -> dict[str, Any]:
    """The fields of ``DIR/config.json`` as saved (not validated: plots read old runs)."""
    path = Path(directory) / CONFIG_FILE
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ProtocolscopeError(f"{path}: not a readable config ({err})") from None
    require(isinstance(config, dict), f"{path}: not a config")
    return config


def read_record(directory: str | Path) -> dict[str, Any]:
    """``DIR/run.json`` (an empty dict if absent or unreadable)."""
    try:
        record = json.loads((Path(directory) / RECORD_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def segments(record: dict[str, Any]) -> list[dict[str, Any]]:
    """The sittings of a ``run.json`` record, oldest first (one for a file from before
    segments)."""
    found = record.get("segments")
    if isinstance(found, list):
        return [seg for seg in found if isinstance(seg, dict)]
    return [{k: record.get(k) for k in SEGMENT_FIELDS}] if record else []


# ----------------------------------------------------------------- metrics.csv


def extra_columns(rows: Iterable[dict[str, float]]) -> list[str]:
    """The columns of ``rows`` beyond :data:`METRICS_FIELDS` (the metrics tracked with
    ``--track-metrics``), in the order they first appear."""
    found: dict[str, None] = {}
    for row in rows:
        found.update((k, None) for k in row if k not in METRICS_FIELDS)
    return list(found)


def metrics_line(row: dict[str, float], extra: Iterable[str] = ()) -> str:
    """One ``metrics.csv`` line; an absent optional value or a NaN tracked one is left
    empty."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(
        [row["epoch"]] + [f"{row[k]:.9g}" if k in row else "" for k in METRICS_FIELDS[1:]]
        + ["" if not np.isfinite(row.get(k, np.nan)) else f"{row[k]:.9g}" for k in extra])
    return buf.getvalue()


def write_metrics(directory: Path, rows: list[dict[str, float]]) -> None:
    """``DIR/metrics.csv`` with its header and ``rows`` (their tracked columns after the
    fixed ones), atomically."""
    extra = extra_columns(rows)
    atomic_write_text(directory / METRICS_FILE, ",".join([*METRICS_FIELDS, *extra]) + "\n"
                      + "".join(metrics_line(r, extra) for r in rows))


def append_metrics(directory: Path, row: dict[str, float]) -> None:
    """One row more: one write, fsync'ed; a failed write leaves no torn line.  A row with
    a tracked column the file lacks (the first tracked row) rewrites the file, atomically,
    with that column added."""
    path = directory / METRICS_FILE
    with open(path, encoding="utf-8") as fh:
        header = next(csv.reader(fh), [])
    extra = header[len(METRICS_FIELDS):]
    if any(k not in METRICS_FIELDS and k not in extra for k in row):
        write_metrics(directory, [*read_metrics(path), row])
    else:
        append_line(path, metrics_line(row, extra))


def read_curve(path: str | Path) -> dict[str, np.ndarray]:
    """A ``metrics.csv`` (or a run directory's) as arrays by column: the columns every row
    has (an older file has no validation columns; a run without validation leaves them
    empty) and the tracked ones (NaN where a row has no value); {} for a missing or empty
    file.  The one learning-curve reader of ``protocolscope plot``, the timeline, the
    report and the analysis scripts."""
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    if not path.is_file():
        return {}
    rows = read_metrics(path)
    keys = [k for k in METRICS_FIELDS if rows and all(k in r for r in rows)]
    curve = {k: np.array([r[k] for r in rows], dtype=np.float64) for k in keys}
    curve.update({k: np.array([r.get(k, np.nan) for r in rows], dtype=np.float64)
                  for k in extra_columns(rows)})
    return curve


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """Rows of a ``metrics.csv``; a torn last line (a crash mid-write) is dropped.

    A row has every :data:`REQUIRED_METRICS` key, the :data:`OPTIONAL_METRICS` keys that
    its file has and its line fills, and every tracked column of its file (NaN where
    empty).
    """
    rows = []
    with open(path, encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        extra = [k for k in reader.fieldnames or () if k not in METRICS_FIELDS]
        for rec in reader:
            try:
                row = {k: float(rec[k]) for k in REQUIRED_METRICS}
                row.update({k: float(rec[k]) for k in OPTIONAL_METRICS if rec.get(k)})
                row.update({k: float(rec[k]) if rec[k] else math.nan for k in extra})
            except (TypeError, ValueError, KeyError):
                continue
            if any(k in rec and rec[k] is None for k in (*OPTIONAL_METRICS, *extra)):
                continue  # torn within the optional or tracked columns
            row["epoch"] = int(row["epoch"])
            rows.append(row)
    return rows


# ----------------------------------------------------------------- create, refuse, resume


#: fields that only choose the game's options: equal when they build the same game
#: (``--game-param n_objects=4`` is Lewis' default, and so the same run as no flag)
_GAME_FIELDS = ("n_agents", "n_steps", "message_bits", "game_params")


#: the fields a resume may change: how long, and whether the epoch is compiled (the
#: same computation: protocolscope.training.compiled)
RESUME_MAY_CHANGE = ("epochs", "compile")


def changed_fields(saved: TrainConfig, config: TrainConfig) -> list[str]:
    """The config fields in which ``config`` differs from a saved run's, less
    :data:`RESUME_MAY_CHANGE`."""
    changed = [f.name for f in config_fields()
               if f.name not in RESUME_MAY_CHANGE
               and getattr(saved, f.name) != getattr(config, f.name)]
    if any(name in _GAME_FIELDS for name in changed) and saved.game == config.game:
        try:
            same_game = saved.make_game().config() == config.make_game().config()
        except ProtocolscopeError:
            same_game = False
        if same_game:
            changed = [name for name in changed if name not in _GAME_FIELDS]
    return changed


def _different(out: Path, saved: TrainConfig, config: TrainConfig) -> str:
    f = changed_fields(saved, config)[0]
    return (f"{out}: --resume with a different config than the saved run ({f}: saved "
            f"{getattr(saved, f)!r}, now {getattr(config, f)!r}; only --epochs and --compile "
            "may change)")


def require_same_config(out: Path, config: TrainConfig) -> None:
    """Refuse to resume ``out`` with another config than its ``config.json`` (if readable)."""
    try:
        saved = TrainConfig.from_dict(json.loads((out / CONFIG_FILE).read_text()))
    except (OSError, ValueError, TypeError):
        return  # unreadable or absent: nothing to compare with, and nothing to keep
    if changed_fields(saved, config):
        raise ProtocolscopeError(_different(out, saved, config))


def resumable_checkpoint(out: Path, config: TrainConfig) -> dict[str, Any]:
    """The raw ``DIR/checkpoint.pt`` of a run that ``config`` may resume, or one line why
    not (another config, past ``epochs``, inference-only)."""
    from protocolscope.runs.checkpoint import checkpoint_config, read_checkpoint_file

    path = out / CHECKPOINT_FILE
    data = read_checkpoint_file(path)
    saved = checkpoint_config(data, path)
    if changed_fields(saved, config):
        raise ProtocolscopeError(_different(out, saved, config))
    require(int(data["epoch"]) <= config.epochs,
            f"{out}: the saved run is at epoch {data['epoch']}, past --epochs {config.epochs}")
    require("optimizer" in data and "rng" in data,
            f"{path}: an inference-only checkpoint cannot be resumed")
    return data


def open_run_dir(out: Path, resume: bool, overwrite: bool,
                 config: TrainConfig) -> tuple[RunLock, bool]:
    """Create and lock ``out`` and check what it holds; returns (the lock, resume).

    Without ``resume`` or ``overwrite`` a directory that holds a run is refused;
    ``overwrite`` removes the run's files (and ``best.pt``).  A ``resume`` of a directory
    that holds a run but no checkpoint yet (killed before its first one) starts it over,
    with a notice: there is nothing to keep.
    """
    require(not (resume and overwrite), "choose one of --resume and --overwrite")
    try:
        is_file = out.exists() and not out.is_dir()
    except OSError:  # e.g. a name too long: mkdir below says so
        is_file = False
    if is_file:
        raise ProtocolscopeError(f"output path {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ProtocolscopeError(f"cannot create output directory {out}: {reason(err)}") from None
    require(os.access(out, os.W_OK), f"output directory {out} is not writable")
    lock = lock_run_dir(out)  # before looking at the files: no one else changes them now
    try:
        existing = [f for f in RUN_FILES if (out / f).exists()]
        if resume and not (out / CHECKPOINT_FILE).exists():
            require(existing, f"{out}: nothing to resume (no checkpoint.pt)")
            require_same_config(out, config)
            print(f"protocolscope: notice: {out} has no checkpoint yet (stopped before its "
                  "first one); starting it over", file=sys.stderr, flush=True)
            resume, overwrite = False, True
        elif not resume and existing and not overwrite:
            raise ProtocolscopeError(
                f"{out} already holds a run ({', '.join(existing)}); "
                "use --resume to continue it or --overwrite to replace it"
            )
        if overwrite:
            for f in existing + [BEST_FILE]:
                try:
                    (out / f).unlink(missing_ok=True)
                except OSError as err:
                    raise ProtocolscopeError(f"cannot remove {out / f}: {reason(err)}") from None
    except BaseException:
        lock.release()
        raise
    return lock, resume


def plan(config: TrainConfig, out: Path) -> tuple[str, str]:
    """What a sweep does with a run directory, as (action, error): ``skip`` (finished),
    ``resume``, ``overwrite`` (started but no checkpoint yet: nothing to keep), ``fresh``
    or ``fail`` (unreadable, or another config)."""
    from protocolscope.runs.checkpoint import read_checkpoint_file

    ckpt = out / CHECKPOINT_FILE
    if not ckpt.exists():
        started = any((out / f).exists() for f in RUN_FILES)
        return ("overwrite" if started else "fresh"), ""
    try:
        data = read_checkpoint_file(ckpt)
        saved = TrainConfig.from_dict(json.loads(data["config"]))
    except (ProtocolscopeError, ValueError, TypeError) as err:
        return "fail", " ".join(str(err).split()) or "unknown error"
    changed = changed_fields(saved, config)
    if changed:
        f = changed[0]
        return "fail", (f"{out} holds a run with a different config ({f}: saved "
                        f"{getattr(saved, f)!r}, spec {getattr(config, f)!r}); "
                        "move it away or change the spec")
    return ("skip" if int(data["epoch"]) == config.epochs else "resume"), ""


def start_files(out: Path, config: TrainConfig, *, resumed_from: int | None,
                history: list[dict[str, float]], extra: dict[str, Any]) -> None:
    """Write ``config.json``, ``run.json`` (this sitting appended to the earlier ones of a
    resumed run; ``extra`` adds keys such as ``data`` and ``population``) and
    ``metrics.csv`` (its header and ``history``) at the start of a sitting."""
    import torch

    from protocolscope.runs.storage import cpu_kind, git_revision
    from protocolscope.version import __version__

    atomic_write_text(out / CONFIG_FILE, config.to_json() + "\n")
    record = {
        "version": __version__,
        "git_revision": git_revision(),
        "command": sys.argv,
        "seed": config.seed,
        "torch": torch.__version__,
        "cpu": cpu_kind(),
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "resumed_from_epoch": resumed_from,
        **extra,
    }
    record["segments"] = segments(read_record(out)) if resumed_from is not None else []
    record["segments"].append({k: record[k] for k in SEGMENT_FIELDS})
    atomic_write_text(out / RECORD_FILE, json.dumps(record, indent=2) + "\n")
    write_metrics(out, history)


# ----------------------------------------------------------------- log sinks


def summary_writer_class() -> Any:
    """``torch.utils.tensorboard.SummaryWriter``, or a one-line error saying what to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ProtocolscopeError(
            'tensorboard logging needs the tensorboard package: '
            'pip install "protocolscope[tensorboard]"'
        ) from None
    return SummaryWriter


def open_summary_writer(summary_writer: Any, out: Path, purge_step: int) -> Any:
    """A TensorBoard writer of ``DIR/tensorboard``; ``purge_step`` drops the events a
    resumed run logged after its checkpoint."""
    directory = out / TENSORBOARD_DIR
    try:
        return summary_writer(str(directory), purge_step=purge_step)
    except OSError as err:
        raise ProtocolscopeError(f"cannot write {directory}: {reason(err)}") from None


def log_scalars(writer: Any, row: dict[str, float]) -> None:
    """A ``metrics.csv`` row's values as TensorBoard scalars at its epoch."""
    for key in [*METRICS_FIELDS[1:], *extra_columns([row])]:
        if key in row:
            writer.add_scalar(key, row[key], row["epoch"])
    writer.flush()
