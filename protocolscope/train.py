"""The training loop: CleanRL-style, one readable function.

``train(config, out_dir)`` writes ``out_dir/config.json``, ``out_dir/run.json``
(package version, git revision, command; a resumed run lists every sitting under
``segments``), ``out_dir/metrics.csv`` (one row per
evaluation) and ``out_dir/checkpoint.pt`` (periodically and at the end, always
atomically).  ``resume=True`` continues from the last checkpoint exactly.  While it
trains, the process holds the run directory's lock (:mod:`protocolscope.rundir`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from protocolscope.checkpoint import (
    Checkpoint,
    checkpoint_config,
    read_checkpoint_file,
    save_checkpoint,
)
from protocolscope.config import TrainConfig
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.evaluate import evaluate_members, evaluate_network
from protocolscope.learner import Learner
from protocolscope.memory import check_memory
from protocolscope.population import PopulationLearner
from protocolscope.rundir import RunLock, lock_run_dir
from protocolscope.storage import append_line, atomic_write_text, git_revision, reason
from protocolscope.version import __version__

#: every row has these; a metrics.csv from before validation has only these
REQUIRED_METRICS = ("epoch", "wall_s", "train_reward", "test_reward", "test_normalised", "loss")
#: empty in a row without validation (``valid_episodes = 0``), absent from older files
OPTIONAL_METRICS = ("valid_reward", "valid_normalised")
METRICS_FIELDS = REQUIRED_METRICS + OPTIONAL_METRICS
#: evaluation episodes come from their own generator, so evaluating never changes training
EVAL_SEED_OFFSET = 1_000_003
#: validation episodes too: another generator, on the training split (docs/rundir.md)
VALID_SEED_OFFSET = 2_000_029
VALID_SPLIT = "train"
RUN_FILES = ("checkpoint.pt", "metrics.csv", "config.json")  # "holds a run"
BEST_FILE = "best.pt"  # removed by --overwrite with the files above
#: default bound on the wall time between two checkpoints: a crash loses at most this much
CHECKPOINT_SECONDS = 120.0
_clock = time.monotonic  # the checkpoint cadence's clock (a test may replace it)
_stop = threading.Event()  # set by request_stop(), e.g. from a signal handler
_active = [0]  # train() calls in progress in this process
#: callables run after every checkpoint, once each member's checkpoint.pt is written (a
#: Ray sweep ships the run's files home from there: protocolscope.sweep.run_task_remote)
checkpoint_hooks: list[Callable[[], None]] = []


class TrainingDiverged(ProtocolscopeError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


class TrainingStopped(ProtocolscopeError):
    """:func:`request_stop` was called: the run checkpointed its last epoch and stopped."""


def request_stop() -> None:
    """Ask the running :func:`train` to checkpoint after its current epoch and stop with
    :class:`TrainingStopped` (resumable).  Safe to call from a signal handler."""
    _stop.set()


def is_training() -> bool:
    """Whether a :func:`train` call is in progress in this process."""
    return _active[0] > 0


@dataclass
class TrainResult:
    config: TrainConfig
    history: list[dict[str, float]]
    checkpoint_path: Path | None
    checkpoint: Checkpoint
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def final(self) -> dict[str, float]:
        return self.history[-1] if self.history else {}


def _metrics_line(row: dict[str, float]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(
        [row["epoch"]] + [f"{row[k]:.9g}" if k in row else "" for k in METRICS_FIELDS[1:]]
    )
    return buf.getvalue()


def _append_line(path: Path, line: str) -> None:
    append_line(path, line)  # one write, fsync'ed; a failed write leaves no torn line


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """Rows of a ``metrics.csv``; a torn last line (a crash mid-write) is dropped.

    A row has every :data:`REQUIRED_METRICS` key, and the :data:`OPTIONAL_METRICS` keys
    that its file has and its line fills.
    """
    rows = []
    with open(path, encoding="utf-8") as fh:
        for rec in csv.DictReader(fh):
            try:
                row = {k: float(rec[k]) for k in REQUIRED_METRICS}
                row.update({k: float(rec[k]) for k in OPTIONAL_METRICS if rec.get(k)})
            except (TypeError, ValueError, KeyError):
                continue
            if any(k in rec and rec[k] is None for k in OPTIONAL_METRICS):
                continue  # torn within the optional columns
            row["epoch"] = int(row["epoch"])
            rows.append(row)
    return rows


#: what ``run.json`` keeps of every sitting of a run (its ``segments``, oldest first)
SEGMENT_FIELDS = ("version", "git_revision", "command", "torch", "started_at",
                  "resumed_from_epoch")


def _earlier_segments(out: Path) -> list[dict]:
    """The sittings recorded in ``out/run.json`` before this resume (none if unreadable)."""
    try:
        old = json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        return []
    if not isinstance(old, dict):
        return []
    segments = old.get("segments")
    if isinstance(segments, list):
        return [seg for seg in segments if isinstance(seg, dict)]
    return [{k: old.get(k) for k in SEGMENT_FIELDS}]  # a run.json from before segments


def _prepare_dir(out: Path, resume: bool, overwrite: bool,
                 config: TrainConfig) -> tuple[RunLock, bool]:
    """Create and lock ``out`` and check what it holds; returns (the lock, resume).

    A ``resume`` of a directory that holds a run but no checkpoint yet (killed before
    its first one) starts it over, with a notice: there is nothing to keep.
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
        if resume and not (out / "checkpoint.pt").exists():
            require(existing, f"{out}: nothing to resume (no checkpoint.pt)")
            _require_same_config(out, config)
            print(f"protocolscope: notice: {out} has no checkpoint yet (stopped before its "
                  "first one); starting it over", file=sys.stderr, flush=True)
            resume, overwrite = False, True
        elif not resume and existing and not overwrite:
            raise ProtocolscopeError(
                f"{out} already holds a run ({', '.join(existing)}); "
                "use --resume to continue it or --overwrite to replace it"
            )
        if overwrite:
            for f in existing + [BEST_FILE] * (out / BEST_FILE).exists():
                try:
                    (out / f).unlink()
                except OSError as err:
                    raise ProtocolscopeError(f"cannot remove {out / f}: {reason(err)}") from None
    except BaseException:
        lock.release()
        raise
    return lock, resume


def _require_same_config(out: Path, config: TrainConfig) -> None:
    """Refuse to resume ``out`` with another config than its ``config.json`` (if readable)."""
    try:
        saved = TrainConfig.from_dict(json.loads((out / "config.json").read_text()))
    except (OSError, ValueError, TypeError):
        return  # unreadable or absent: nothing to compare with, and nothing to keep
    require(dataclasses.replace(saved, epochs=config.epochs) == config,
            f"{out}: --resume with a different config than the saved run "
            "(only --epochs may change)")


def _summary_writer_class() -> Any:
    """``torch.utils.tensorboard.SummaryWriter``, or a one-line error saying what to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ProtocolscopeError(
            'tensorboard logging needs the tensorboard package: '
            'pip install "protocolscope[tensorboard]"'
        ) from None
    return SummaryWriter


def _open_summary_writer(summary_writer: Any, directory: Path, purge_step: int) -> Any:
    try:
        return summary_writer(str(directory), purge_step=purge_step)
    except OSError as err:
        raise ProtocolscopeError(f"cannot write {directory}: {reason(err)}") from None


def train(
    config: TrainConfig,
    out_dir: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    checkpoint_every: int = 1000,
    snapshot_every: int = 0,
    quiet: bool = False,
    progress: bool | None = None,
    tensorboard: bool = False,
    checkpoint_seconds: float = CHECKPOINT_SECONDS,
    force: bool = False,
) -> TrainResult:
    """Train ``config``; with ``out_dir`` write the run's files there (module docstring).

    ``checkpoint_every`` (epochs) is rounded up to a multiple of ``eval_every``;
    a checkpoint is also written at the end.  ``snapshot_every`` (epochs, 0: off) also
    keeps an inference-only checkpoint of every evaluation whose epoch is a multiple of
    it, as ``out_dir/snapshots/epoch<NNNNNNN>.pt``, to analyse the protocol over
    training.  ``progress`` shows a tqdm bar (default:
    only when stderr is a terminal and not ``quiet``).  ``tensorboard`` also logs the
    metrics.csv scalars to TensorBoard event files in ``out_dir/tensorboard``.

    ``checkpoint_seconds`` also bounds the wall time between two checkpoints (a
    checkpoint between evaluations carries the sums of the next row, so resuming from it
    is exact).  The configuration's estimated peak memory
    (:func:`protocolscope.memory.check_memory`) must fit in the memory available now,
    unless ``force``.  :func:`request_stop` makes a running call checkpoint and raise
    :class:`TrainingStopped`.
    """
    outs = [Path(out_dir)] if out_dir is not None else [None]
    return _train_runs([config], outs, resume, overwrite, checkpoint_every, snapshot_every,
                       quiet, progress, tensorboard, checkpoint_seconds, force)[0]


def member_dir(out_dir: str | Path, seed: int) -> Path:
    """The run directory of the member of seed ``seed`` of a population in ``out_dir``."""
    return Path(out_dir) / f"seed-{seed}"


def train_population(
    config: TrainConfig,
    seeds: Sequence[int],
    out_dir: str | Path | None = None,
    *,
    out_dirs: Sequence[str | Path] | None = None,
    **options: Any,
) -> list[TrainResult]:
    """Train ``config`` once per seed, as one population (docs/population.md).

    Member k is the run of ``dataclasses.replace(config, seed=seeds[k])``; with
    ``out_dir`` its files are those :func:`train` writes, in ``out_dir/seed-<seed>/``
    (:func:`member_dir`), or in ``out_dirs[k]`` where those are given (a sweep's run
    directories), and its ``run.json`` names the population.  ``options`` are
    those of :func:`train`.  A member whose loss becomes NaN or infinite is stopped and
    reported (its result's ``extra["diverged"]``); the others go on.
    """
    seeds = list(seeds)
    require(seeds and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                          for s in seeds), f"seeds must be non-negative integers, got {seeds!r}")
    require(len(set(seeds)) == len(seeds), f"seeds repeat: {seeds!r}")
    configs = [dataclasses.replace(config, seed=s) for s in seeds]
    require(out_dir is None or out_dirs is None, "give out_dir or out_dirs, not both")
    if out_dirs is not None:
        require(len(out_dirs) == len(seeds), "one out_dirs entry per seed")
        outs: list[Path | None] = [Path(d) for d in out_dirs]
    elif out_dir is not None:
        outs = [member_dir(out_dir, s) for s in seeds]
    else:
        outs = [None] * len(seeds)
    defaults = dict(resume=False, overwrite=False, checkpoint_every=1000, snapshot_every=0,
                    quiet=False, progress=None, tensorboard=False,
                    checkpoint_seconds=CHECKPOINT_SECONDS, force=False)
    unknown = sorted(set(options) - set(defaults))
    require(not unknown, f"train_population() got an unknown option {unknown[:1]}")
    o = {**defaults, **options}
    return _train_runs(configs, outs, o["resume"], o["overwrite"], o["checkpoint_every"],
                       o["snapshot_every"], o["quiet"], o["progress"], o["tensorboard"],
                       o["checkpoint_seconds"], o["force"])


def _train_runs(configs: list[TrainConfig], outs: list[Path | None], resume: bool,
                overwrite: bool, checkpoint_every: int, snapshot_every: int, quiet: bool,
                progress: bool | None, tensorboard: bool, checkpoint_seconds: float,
                force: bool) -> list[TrainResult]:
    """Check the arguments, lock every run directory, then :func:`_train`."""
    for config in configs:
        config.validate()
    require(isinstance(checkpoint_every, int) and checkpoint_every > 0,
            f"checkpoint_every must be a positive integer, got {checkpoint_every!r}")
    require(isinstance(snapshot_every, int) and snapshot_every >= 0,
            f"snapshot_every must be a non-negative integer, got {snapshot_every!r}")
    require(isinstance(checkpoint_seconds, (int, float))
            and not isinstance(checkpoint_seconds, bool)
            and math.isfinite(checkpoint_seconds) and checkpoint_seconds > 0,
            f"checkpoint_seconds must be a finite number > 0, got {checkpoint_seconds!r}")
    has_out = outs[0] is not None
    require(not snapshot_every or has_out, "snapshots need an output directory")
    summary_writer = _summary_writer_class() if tensorboard else None
    check_memory(configs[0], force=force, members=len(configs))  # before anything is written
    locks: list[RunLock] = []
    resumes = []
    try:
        for config, out in zip(configs, outs, strict=True):
            if out is not None:
                lock, member_resume = _prepare_dir(out, resume, overwrite, config)
                locks.append(lock)
                resumes.append(member_resume)
            else:
                require(not resume, "resume needs an output directory")
                require(not tensorboard, "tensorboard needs an output directory")
                resumes.append(False)
        require(len(set(resumes)) == 1,
                "some members of the population have a checkpoint and some not: resume "
                "or --overwrite them one by one")
        _active[0] += 1
        try:
            return _train(configs, outs, resumes[0], checkpoint_every, snapshot_every, quiet,
                          progress, summary_writer, float(checkpoint_seconds))
        finally:
            _active[0] -= 1
    finally:
        for lock in locks:
            lock.release()


def _evaluate(learner: Any, game: Any, method: str, episodes: int, seeds: list[int],
              split: str) -> list[dict[str, Any]] | None:
    """Greedy evaluation of every run (one record each) on ``split``; None for 0 episodes."""
    if not episodes:
        return None
    if len(seeds) == 1:
        return [evaluate_network(learner.net, game, method, learner.dru, episodes=episodes,
                                 seed=seeds[0], split=split)]
    return evaluate_members(learner.net, game, method, learner.dru, episodes=episodes,
                            seeds=seeds, split=split)


def _improves(row: dict[str, float], best: dict[str, Any] | None) -> bool:
    """Whether ``row``'s validation beats ``best`` (strictly: the first of equals stays)."""
    return best is None or row["valid_normalised"] > best["valid_normalised"]


def _train(configs: list[TrainConfig], outs: list[Path | None], resume: bool,
           checkpoint_every: int, snapshot_every: int, quiet: bool, progress: bool | None,
           summary_writer: Any, checkpoint_seconds: float) -> list[TrainResult]:
    """The loop of :func:`train` for S >= 1 runs of one config, once every ``out`` is
    locked.  One run trains with :class:`Learner`, several with
    :class:`~protocolscope.population.PopulationLearner`; every list below has one entry
    per run."""
    config, size = configs[0], len(configs)
    torch.set_num_threads(config.threads)
    game = config.make_game()
    if size == 1:
        torch.manual_seed(config.seed)  # network initialisation
        learner: Any = Learner(config, game)
    else:
        learner = PopulationLearner(configs, game)  # seeds each member's initialisation
    gens = [torch.Generator().manual_seed(c.seed) for c in configs]
    streams: Any = gens[0] if size == 1 else gens
    start_epoch, wall_before = 0, 0.0
    histories: list[list[dict[str, float]]] = [[] for _ in configs]
    partials: list[Any] = [None] * size
    bests: list[dict[str, Any] | None] = [None] * size  # the best validation so far
    population = ({"seeds": [c.seed for c in configs], "members": size}
                  if size > 1 else None)

    if resume:
        datas, epochs = [], set()
        for cfg, out in zip(configs, outs, strict=True):
            data = read_checkpoint_file(out / "checkpoint.pt")
            saved = checkpoint_config(data, out / "checkpoint.pt")
            # a resumed run may be given more epochs; everything else must match
            same = dataclasses.replace(saved, epochs=cfg.epochs) == cfg
            require(same, f"{out}: --resume with a different config than the saved run "
                          "(only --epochs may change)")
            require(int(data["epoch"]) <= cfg.epochs,
                    f"{out}: the saved run is at epoch {data['epoch']}, past --epochs "
                    f"{cfg.epochs}")
            require("optimizer" in data and "rng" in data,
                    f"{out / 'checkpoint.pt'}: an inference-only checkpoint cannot be resumed")
            datas.append(data)
            epochs.add(int(data["epoch"]))
        require(len(epochs) == 1, f"the members' checkpoints are at different epochs "
                                  f"({', '.join(map(str, sorted(epochs)))}): resume them one "
                                  "by one (each member directory is a run of its own)")
        if size == 1:
            learner.net.load_state_dict(datas[0]["model"])
            learner.target.load_state_dict(datas[0]["target"])
            learner.optimizer.load_state_dict(datas[0]["optimizer"])
        else:
            learner.load_members(datas)
        for gen, data in zip(gens, datas, strict=True):
            gen.set_state(data["rng"])
        start_epoch = epochs.pop()
        wall_before = max(float(d["wall_s"]) for d in datas)
        partials = [d.get("partial") for d in datas]  # checkpoints between two evaluations
        bests = [d.get("best") for d in datas]
        for k, out in enumerate(outs):
            if (out / "metrics.csv").exists():
                histories[k] = [r for r in read_metrics(out / "metrics.csv")
                                if r["epoch"] <= start_epoch]
    for cfg, out, history in zip(configs, outs, histories, strict=True):
        if out is None:
            continue
        atomic_write_text(out / "config.json", cfg.to_json() + "\n")
        record = {
            "version": __version__,
            "git_revision": git_revision(),
            "command": sys.argv,
            "seed": cfg.seed,
            "torch": torch.__version__,
            "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "resumed_from_epoch": start_epoch if resume else None,
            "data": game.data.source if hasattr(game, "data") else None,
        }
        if population is not None:
            record["population"] = population
        record["segments"] = _earlier_segments(out) if resume else []
        record["segments"].append({k: record[k] for k in SEGMENT_FIELDS})
        atomic_write_text(out / "run.json", json.dumps(record, indent=2) + "\n")
        header = ",".join(METRICS_FIELDS) + "\n"
        atomic_write_text(out / "metrics.csv", header + "".join(_metrics_line(r) for r in history))

    every = max(1, math.ceil(checkpoint_every / config.eval_every)) * config.eval_every
    show = (not quiet and sys.stderr.isatty()) if progress is None else progress
    bar = None
    if show:
        from tqdm import tqdm

        what = f"{config.game}/{config.method}" + (f" x{size}" if size > 1 else "")
        bar = tqdm(total=config.epochs, initial=start_epoch, desc=what,
                   unit="ep", dynamic_ncols=True, leave=False)
    eval_seeds = [c.seed + EVAL_SEED_OFFSET for c in configs]
    valid_seeds = [c.seed + VALID_SEED_OFFSET for c in configs]
    t0 = time.perf_counter()
    loss_sum = torch.zeros(size)
    reward_sum = torch.zeros(size)
    count = 0
    if partials[0]:  # the sums since the last evaluation, as the interrupted run had them
        loss_sum += torch.stack([torch.as_tensor(p["loss_sum"]).reshape(()) for p in partials])
        reward_sum += torch.stack([torch.as_tensor(p["reward_sum"]).reshape(())
                                   for p in partials])
        count = int(partials[0]["count"])
    ckpt_paths = [out / "checkpoint.pt" if out is not None else None for out in outs]
    writers = [None] * size
    if summary_writer is not None:  # a resumed run drops the events logged after its checkpoint
        writers = [_open_summary_writer(summary_writer, out / "tensorboard", start_epoch + 1)
                   for out in outs]
    alive = [True] * size  # False: the member diverged and was stopped
    diverged: list[str | None] = [None] * size
    last_save = _clock()

    def member(k: int) -> tuple[Any, Any, Any]:
        """(online, target, optimiser) of run k, as a single run's."""
        if size == 1:
            return learner.net, learner.target, learner.optimizer
        return learner.member(k)

    def save(epoch: int, wall: float) -> None:
        nonlocal last_save
        for k, path in enumerate(ckpt_paths):
            if path is None or not alive[k]:
                continue
            net, target, optimizer = member(k)
            save_checkpoint(path, configs[k], net, epoch, target=target, optimizer=optimizer,
                            generator=gens[k], wall_s=wall,
                            partial={"loss_sum": loss_sum[k].clone(),
                                     "reward_sum": reward_sum[k].clone(), "count": count},
                            best=bests[k])
        last_save = _clock()
        for hook in checkpoint_hooks:
            hook()

    def overdue() -> bool:
        """A checkpoint is due by the clock, or because a stop was requested."""
        return _stop.is_set() or _clock() - last_save >= checkpoint_seconds

    wall = wall_before
    stopped_at = None
    for epoch in range(start_epoch, config.epochs):
        if epoch > 0 and epoch % config.target_update == 0:
            learner.sync_target()
        loss, reward = learner.train_epoch(streams)
        loss_sum += loss
        reward_sum += reward
        count += 1
        done = epoch + 1
        if done % config.eval_every and done != config.epochs:
            if overdue():
                wall = wall_before + time.perf_counter() - t0
                save(done, wall)
            if _stop.is_set():
                stopped_at = done
                break
            continue
        mean_loss = [x / count for x in loss_sum.tolist()]
        for k in range(size):
            if alive[k] and not math.isfinite(mean_loss[k]):
                where = f"; the last good checkpoint is {ckpt_paths[k]}" if ckpt_paths[k] else ""
                message = f"training diverged: loss is {mean_loss[k]} at epoch {done}{where}"
                if size == 1:
                    raise TrainingDiverged(message)
                alive[k], diverged[k] = False, message
                learner.active[k] = False
                print(f"protocolscope: warning: seed {configs[k].seed}: {message}; the other "
                      "members go on", file=sys.stderr, flush=True)
        if not any(alive):
            raise TrainingDiverged(f"every member of the population diverged by epoch {done}")
        evs = _evaluate(learner, game, config.method, config.eval_episodes, eval_seeds, "test")
        valids = _evaluate(learner, game, config.method, config.validation_episodes,
                           valid_seeds, VALID_SPLIT)
        wall = wall_before + time.perf_counter() - t0
        rewards = [x / count for x in reward_sum.tolist()]
        for k in range(size):
            if not alive[k]:
                continue
            row = {"epoch": done, "wall_s": wall, "train_reward": rewards[k],
                   "test_reward": evs[k]["mean_reward"],
                   "test_normalised": evs[k]["normalised_reward"], "loss": mean_loss[k]}
            if valids is not None:
                row.update(valid_reward=valids[k]["mean_reward"],
                           valid_normalised=valids[k]["normalised_reward"])
            histories[k].append(row)
            out = outs[k]
            if out is not None:
                _append_line(out / "metrics.csv", _metrics_line(row))
            if valids is not None and _improves(row, bests[k]):
                bests[k] = {key: row[key] for key in ("epoch",) + OPTIONAL_METRICS}
                if out is not None:  # before the checkpoint that records it
                    save_checkpoint(out / BEST_FILE, configs[k], member(k)[0], done,
                                    wall_s=wall, best=bests[k])
            if writers[k] is not None:
                for key in METRICS_FIELDS[1:]:
                    if key in row:
                        writers[k].add_scalar(key, row[key], done)
                writers[k].flush()
        loss_sum.zero_()
        reward_sum.zero_()
        count = 0
        if outs[0] is not None:
            if done % every == 0 or done == config.epochs or overdue():
                save(done, wall)
            if snapshot_every and done % snapshot_every == 0:
                for k, out in enumerate(outs):
                    if not alive[k]:
                        continue
                    try:
                        (out / "snapshots").mkdir(exist_ok=True)
                    except OSError as err:
                        raise ProtocolscopeError(
                            f"cannot create {out / 'snapshots'}: {reason(err)}") from None
                    save_checkpoint(out / "snapshots" / f"epoch{done:07d}.pt", configs[k],
                                    member(k)[0], done, wall_s=wall)
        if bar is not None:
            bar.update(done - bar.n)
            first = next(k for k in range(size) if alive[k])
            bar.set_postfix(test=f"{evs[first]['normalised_reward']:.3f}",
                            loss=f"{mean_loss[first]:.3g}")
        if _stop.is_set():
            stopped_at = done
            break
    if bar is not None:
        bar.close()
    for writer in writers:
        if writer is not None:
            writer.close()
    if stopped_at is not None:
        _stop.clear()
        where = (f"; {ckpt_paths[0].parent if size == 1 else 'each member directory'} holds "
                 f"epoch {stopped_at}, continue with --resume" if ckpt_paths[0] is not None
                 else "")
        raise TrainingStopped(f"training stopped on request at epoch {stopped_at}{where}")
    results = []
    meta = {"version": __version__, "git_revision": git_revision(), "wall_s": wall}
    for k in range(size):
        net = member(k)[0].eval()
        checkpoint = Checkpoint(path=ckpt_paths[k] or Path("<memory>"), config=configs[k],
                                game=game, net=net, epoch=config.epochs, meta=dict(meta))
        extra: dict[str, Any] = {"learner": learner}
        if diverged[k]:
            extra["diverged"] = diverged[k]
        if bests[k] is not None:
            extra["best"] = bests[k]
        results.append(TrainResult(config=configs[k], history=histories[k],
                                   checkpoint_path=ckpt_paths[k], checkpoint=checkpoint,
                                   wall_s=wall, extra=extra))
    return results
