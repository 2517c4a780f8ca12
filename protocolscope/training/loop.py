"""The training loop (:func:`_train`): epochs of the learner, evaluations, checkpoints,
and the callbacks (:mod:`protocolscope.training.callbacks`) that do the rest.

``train(config, out_dir)`` trains and writes the run directory that
:mod:`protocolscope.runs.rundir` defines (docs/rundir.md): ``config.json``, ``run.json``,
``metrics.csv`` (one row per evaluation), ``checkpoint.pt`` (periodically and at the
end, always atomically) and ``best.pt`` (the best validation so far).  ``resume=True``
continues from the last checkpoint exactly.  While it trains, the process holds the run
directory's lock.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from protocolscope.algorithms import get_channel
from protocolscope.algorithms.rollout import rollout
from protocolscope.config import TrainConfig
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.model.device import generator, on_device, resolve
from protocolscope.runs import rundir
from protocolscope.runs.checkpoint import Checkpoint, save_checkpoint
from protocolscope.runs.rundir import (
    RunLock,
    member_dir,
    read_metrics,
)
from protocolscope.runs.storage import git_revision
from protocolscope.training.callbacks import Callback, default_callbacks
from protocolscope.training.learner import Learner
from protocolscope.training.memory import check_memory
from protocolscope.training.runoptions import RunOptions
from protocolscope.version import __version__

#: evaluation episodes come from their own generator, so evaluating never changes training
EVAL_SEED_OFFSET = 1_000_003
#: validation episodes too: another generator, on the training split (docs/rundir.md)
VALID_SEED_OFFSET = 2_000_029
VALID_SPLIT = "train"
_clock = time.monotonic  # the checkpoint cadence's clock (a test may replace it)
_stop = threading.Event()  # set by request_stop(), e.g. from a signal handler
_active = [0]  # train() calls in progress in this process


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


def train(
    config: TrainConfig,
    out_dir: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    quiet: bool = False,
    progress: bool | None = None,
    callbacks: Sequence[Callback] = (),
    **options: Any,
) -> TrainResult:
    """Train ``config``; with ``out_dir`` write the run's files there (module docstring).

    ``callbacks`` (:class:`~protocolscope.training.callbacks.Callback`) run at every event
    of the loop, before the built-in ones that write files (so a column they add to a
    row reaches ``metrics.csv``).

    ``resume`` continues from ``out_dir``'s checkpoint, ``overwrite`` replaces what is
    there; ``progress`` shows a tqdm bar (default: only when stderr is a terminal and
    not ``quiet``).  ``options`` are the fields of
    :class:`~protocolscope.training.runoptions.RunOptions` (``checkpoint_every``,
    ``checkpoint_seconds``, ``snapshot_every``, ``tensorboard``, ``force``).  The
    configuration's estimated peak memory (:func:`protocolscope.training.memory.check_memory`)
    must fit in the memory available now, unless ``force``.  :func:`request_stop` makes
    a running call checkpoint and raise :class:`TrainingStopped`.
    """
    outs = [Path(out_dir)] if out_dir is not None else [None]
    return _train_runs([config], outs, _run_options(options, "train"), resume=resume,
                       overwrite=overwrite, quiet=quiet, progress=progress,
                       callbacks=callbacks)[0]


def _run_options(options: dict[str, Any], caller: str) -> RunOptions:
    known = {f.name for f in dataclasses.fields(RunOptions)}
    unknown = sorted(set(options) - known)
    require(not unknown, f"{caller}() got an unknown option {unknown[:1]}")
    return RunOptions(**options)


def train_population(
    config: TrainConfig,
    seeds: Sequence[int],
    out_dir: str | Path | None = None,
    *,
    out_dirs: Sequence[str | Path] | None = None,
    resume: bool = False,
    overwrite: bool = False,
    quiet: bool = False,
    progress: bool | None = None,
    callbacks: Sequence[Callback] = (),
    **options: Any,
) -> list[TrainResult]:
    """Train ``config`` once per seed, as one population (docs/population.md).

    Member k is the run of ``dataclasses.replace(config, seed=seeds[k])``; with
    ``out_dir`` its files are those :func:`train` writes, in ``out_dir/seed-<seed>/``
    (:func:`~protocolscope.runs.rundir.member_dir`), or in ``out_dirs[k]`` where those are
    given (a sweep's run directories), and its ``run.json`` names the population.  ``options`` are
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
    return _train_runs(configs, outs, _run_options(options, "train_population"),
                       resume=resume, overwrite=overwrite, quiet=quiet, progress=progress,
                       callbacks=callbacks)


def _train_runs(configs: list[TrainConfig], outs: list[Path | None], options: RunOptions, *,
                resume: bool, overwrite: bool, quiet: bool, progress: bool | None,
                callbacks: Sequence[Callback] = ()) -> list[TrainResult]:
    """Check the arguments, lock every run directory, then :func:`_train`."""
    for config in configs:
        config.validate()
    device = resolve(configs[0].device)  # a missing CUDA device: before anything is written
    has_out = outs[0] is not None
    require(not options.snapshot_every or has_out, "snapshots need an output directory")
    require(has_out or not resume, "resume needs an output directory")
    require(has_out or not options.tensorboard, "tensorboard needs an output directory")
    require(has_out or not options.track_metrics, "--track-metrics needs an output directory")
    # unknown metric names, a missing TensorBoard: before anything is written
    sinks = default_callbacks(options, has_out, quiet, progress, EVAL_SEED_OFFSET, callbacks)
    check_memory(configs[0], force=options.force, members=len(configs))  # before any write
    locks: list[RunLock] = []
    resumes = []
    try:
        for config, out in zip(configs, outs, strict=True):
            if out is not None:
                lock, member_resume = rundir.open_run_dir(out, resume, overwrite, config)
                locks.append(lock)
                resumes.append(member_resume)
            else:
                resumes.append(False)
        require(len(set(resumes)) == 1,
                "some members of the population have a checkpoint and some not: resume "
                "or --overwrite them one by one")
        _active[0] += 1
        try:
            with on_device(device):  # every tensor of the runs is created there
                return _train(configs, outs, resumes[0], options, sinks)
        finally:
            _active[0] -= 1
    finally:
        for lock in locks:
            lock.release()


def evaluate_members(net: Any, dru: Any, game: Any, method: str, episodes: int,
                     seeds: list[int], split: str) -> list[dict[str, Any]] | None:
    """Greedy evaluation of every run of the (population) network ``net`` on ``split``
    (None for 0 episodes): member k plays ``episodes`` episodes from generator
    ``seeds[k]`` through the DRU's execution channel, in eval mode (batch norm on running
    statistics), the episodes that :func:`protocolscope.evaluate` of its checkpoint plays."""
    if not episodes:
        return None
    was_training = net.training
    net.eval()
    try:
        with torch.inference_mode():
            trace = rollout(net, game, episodes, [generator(s) for s in seeds],
                            channel=get_channel(method, game.message_bits), dru=dru,
                            split=split)
    finally:
        net.train(was_training)
    means = trace.episode_reward.view(len(seeds), episodes).mean(1).tolist()
    oracle = game.oracle_reward()
    return [{"mean_reward": m, "normalised_reward": m / oracle} for m in means]


def _train(configs: list[TrainConfig], outs: list[Path | None], resume: bool,
           options: RunOptions, callbacks: Sequence[Callback]) -> list[TrainResult]:
    """The loop of :func:`train` for S >= 1 runs of one config, once every ``out`` is
    locked: an epoch of the algorithm, every ``eval_every`` epochs an evaluation that the
    callbacks log, and a checkpoint when one is due.  The run directories' files are
    :mod:`protocolscope.runs.rundir`'s."""
    config = configs[0]
    torch.set_num_threads(config.threads)
    runs = _start(configs, outs, resume)
    every = max(1, math.ceil(options.checkpoint_every / config.eval_every)) * config.eval_every
    t0, last_save, stopped_at = time.perf_counter(), _clock(), None

    def wall() -> float:
        return runs.wall_before + time.perf_counter() - t0

    started: list[Callback] = []
    runs.done = runs.epoch
    try:
        for callback in callbacks:
            callback.on_train_start(runs)
            started.append(callback)
        for epoch in range(runs.epoch, config.epochs):
            runs.tally.add(*runs.learner.train_epoch(runs.gens, epoch))
            done = runs.done = epoch + 1
            for callback in callbacks:
                callback.on_epoch_end(runs, done)
            if done % config.eval_every == 0 or done == config.epochs:
                rows = _evaluation(runs, done, wall)
                for k, row in enumerate(rows):
                    if row is not None:
                        runs.histories[k].append(row)
                for callback in callbacks:
                    callback.on_evaluation(runs, rows)
            finished = runs.stop_training or done == config.epochs
            overdue = _stop.is_set() or _clock() - last_save >= options.checkpoint_seconds
            if outs[0] is not None and (done % every == 0 or finished or overdue):
                _checkpoint(runs, done, wall(), callbacks)
                last_save = _clock()
            if _stop.is_set():
                stopped_at = done
                break
            if runs.stop_training:
                break
    finally:
        for callback in started:
            callback.on_train_end(runs)
    if stopped_at is not None:
        _stop.clear()
        raise TrainingStopped(f"training stopped on request at epoch {stopped_at}"
                              + _where(outs, stopped_at))
    return _results(runs)


@dataclass
class _Tally:
    """The sums of every run's TD loss and training reward since the last evaluation."""

    loss: torch.Tensor
    reward: torch.Tensor
    count: int = 0

    @classmethod
    def resumed(cls, size: int, partials: list[Any]) -> _Tally:
        """Zero sums, or those that checkpoints between two evaluations carry."""
        tally = cls(torch.zeros(size), torch.zeros(size))
        if partials[0]:  # the sums since the last evaluation, as the interrupted run had them
            tally.loss += torch.stack([torch.as_tensor(p["loss_sum"]).reshape(())
                                       for p in partials]).to(tally.loss.device)
            tally.reward += torch.stack([torch.as_tensor(p["reward_sum"]).reshape(())
                                         for p in partials]).to(tally.reward.device)
            tally.count = int(partials[0]["count"])
        return tally

    def add(self, loss: Any, reward: Any) -> None:
        self.loss += loss
        self.reward += reward
        self.count += 1

    def means(self) -> tuple[list[float], list[float]]:
        return ([x / self.count for x in self.loss.tolist()],
                [x / self.count for x in self.reward.tolist()])

    def reset(self) -> None:
        self.loss.zero_()
        self.reward.zero_()
        self.count = 0

    def partial(self, k: int) -> dict[str, Any]:
        return {"loss_sum": self.loss[k].clone(), "reward_sum": self.reward[k].clone(),
                "count": self.count}


@dataclass
class Runs:
    """The S >= 1 runs being trained: one :class:`Learner` and, per run, its generator,
    run directory (or None), history, best validation and state.  What every callback
    gets; a callback sets :attr:`stop_training` to end the loop after this epoch."""

    configs: list[TrainConfig]
    outs: list[Path | None]
    game: Any
    learner: Any
    gens: list[torch.Generator]
    epoch: int = 0  # epochs trained before this sitting
    wall_before: float = 0.0
    wall: float | None = None  # training wall time at the last evaluation or checkpoint
    tally: _Tally | None = None
    histories: list[list[dict[str, float]]] = field(default_factory=list)
    bests: list[dict[str, Any] | None] = field(default_factory=list)
    alive: list[bool] = field(default_factory=list)  # False: diverged, stopped
    diverged: list[str | None] = field(default_factory=list)
    done: int = 0  # epochs trained so far
    stop_training: bool = False

    def __post_init__(self) -> None:
        size = len(self.configs)
        self.histories = [[] for _ in range(size)]
        self.bests, self.alive, self.diverged = [None] * size, [True] * size, [None] * size

    @property
    def size(self) -> int:
        return len(self.configs)

    def member(self, k: int) -> tuple[Any, Any, Any]:
        """(online network, extra networks, optimiser state) of run k, as a single run's."""
        return self.learner.member(k)


def _start(configs: list[TrainConfig], outs: list[Path | None], resume: bool) -> Runs:
    """Every run's network and generator (restored from its checkpoint with ``resume``),
    and its run directory's files for this sitting."""
    config, size = configs[0], len(configs)
    game = config.make_game()
    learner = Learner(configs, game)  # seeds each member's initialisation
    runs = Runs(configs, outs, game, learner,
                 [generator(c.seed) for c in configs])
    if config.init_from is not None and not resume:  # a resumed run has its own weights
        learner.start_from(config.init_from)
    partials = _restore(runs) if resume else [None] * size
    runs.tally, runs.wall = _Tally.resumed(size, partials), runs.wall_before
    extra: dict[str, Any] = {"data": game.data.source if hasattr(game, "data") else None}
    if size > 1:
        extra["population"] = {"seeds": [c.seed for c in configs], "members": size}
    for cfg, out, history in zip(configs, outs, runs.histories, strict=True):
        if out is not None:
            rundir.start_files(out, cfg, resumed_from=runs.epoch if resume else None,
                               history=history, extra=extra)
    return runs


def _restore(runs: Runs) -> list[Any]:
    """Load every run's checkpoint (all at one epoch) into the learner and generators and
    its ``metrics.csv`` rows up to it; returns the checkpoints' ``partial`` sums."""
    datas = [rundir.resumable_checkpoint(out, cfg)
             for cfg, out in zip(runs.configs, runs.outs, strict=True)]
    epochs = {int(d["epoch"]) for d in datas}
    require(len(epochs) == 1, f"the members' checkpoints are at different epochs "
                              f"({', '.join(map(str, sorted(epochs)))}): resume them one "
                              "by one (each member directory is a run of its own)")
    runs.learner.load_members(datas)
    for gen, data in zip(runs.gens, datas, strict=True):
        gen.set_state(data["rng"])
    runs.epoch = epochs.pop()
    runs.wall_before = max(float(d["wall_s"]) for d in datas)
    runs.bests = [d.get("best") for d in datas]
    for k, out in enumerate(runs.outs):
        if (out / rundir.METRICS_FILE).exists():
            runs.histories[k] = [r for r in read_metrics(out / rundir.METRICS_FILE)
                                 if r["epoch"] <= runs.epoch]
    return [d.get("partial") for d in datas]


def _evaluation(runs: Runs, done: int, wall: Callable[[], float]) -> list[dict | None]:
    """Every run's row of ``metrics.csv`` after epoch ``done`` (None for a stopped run):
    the means since the last row, the test and the validation evaluation.  A run whose
    loss is no longer finite is stopped first (raised when none is left)."""
    config = runs.configs[0]
    mean_loss, rewards = runs.tally.means()
    _stop_diverged(runs, mean_loss, done)
    net, dru = runs.learner.net, runs.learner.dru
    evs = evaluate_members(net, dru, runs.game, config.method, config.eval_episodes,
                           [c.seed + EVAL_SEED_OFFSET for c in runs.configs], "test")
    valids = evaluate_members(net, dru, runs.game, config.method,
                              config.validation_episodes,
                              [c.seed + VALID_SEED_OFFSET for c in runs.configs], VALID_SPLIT)
    runs.wall = wall()
    rows: list[dict | None] = []
    for k in range(runs.size):
        row = {"epoch": done, "wall_s": runs.wall, "train_reward": rewards[k],
               "test_reward": evs[k]["mean_reward"],
               "test_normalised": evs[k]["normalised_reward"], "loss": mean_loss[k]}
        if valids is not None:
            row.update(valid_reward=valids[k]["mean_reward"],
                       valid_normalised=valids[k]["normalised_reward"])
        rows.append(row if runs.alive[k] else None)
    runs.tally.reset()
    return rows


def _stop_diverged(runs: Runs, mean_loss: list[float], done: int) -> None:
    """Stop every run whose mean loss is NaN or infinite; raise when none is left."""
    for k in range(runs.size):
        if runs.alive[k] and not math.isfinite(mean_loss[k]):
            out = runs.outs[k]
            where = (f"; the last good checkpoint is {out / rundir.CHECKPOINT_FILE}"
                     if out is not None else "")
            message = f"training diverged: loss is {mean_loss[k]} at epoch {done}{where}"
            runs.alive[k], runs.diverged[k] = False, message
            runs.learner.active[k] = False
            if any(runs.alive):
                print(f"protocolscope: warning: seed {runs.configs[k].seed}: {message}; the "
                      "other members go on", file=sys.stderr, flush=True)
    if not any(runs.alive):
        stopped = [m for m in runs.diverged if m]
        raise TrainingDiverged(stopped[0] if len(stopped) == 1 else
                               f"every member of the population diverged by epoch {done}")


def _checkpoint(runs: Runs, done: int, wall: float, callbacks: Sequence[Callback]) -> None:
    """Every live run's ``checkpoint.pt`` at epoch ``done``, then the callbacks'
    :meth:`~protocolscope.training.callbacks.Callback.on_checkpoint`."""
    runs.wall = wall
    for k, out in enumerate(runs.outs):
        if out is None or not runs.alive[k]:
            continue
        net, extra, optimizer = runs.member(k)
        save_checkpoint(out / rundir.CHECKPOINT_FILE, runs.configs[k], net, done,
                        target=extra.get("target"), optimizer=optimizer, generator=runs.gens[k],
                        wall_s=wall, partial=runs.tally.partial(k), best=runs.bests[k])
    for callback in callbacks:
        callback.on_checkpoint(runs, done)


def _where(outs: list[Path | None], epoch: int) -> str:
    """Where a stopped run can be continued from, for its message."""
    if outs[0] is None:
        return ""
    where = outs[0] if len(outs) == 1 else "each member directory"
    return f"; {where} holds epoch {epoch}, continue with --resume"


def _results(runs: Runs) -> list[TrainResult]:
    """One :class:`TrainResult` per run, its network in eval mode."""
    meta = {"version": __version__, "git_revision": git_revision(), "wall_s": runs.wall}
    results = []
    for k, (config, out) in enumerate(zip(runs.configs, runs.outs, strict=True)):
        path = out / rundir.CHECKPOINT_FILE if out is not None else None
        checkpoint = Checkpoint(path=path or Path("<memory>"), config=config, game=runs.game,
                                net=runs.member(k)[0].eval(), epoch=runs.done,
                                meta=dict(meta))
        extra: dict[str, Any] = {"learner": runs.learner}
        if runs.diverged[k]:
            extra["diverged"] = runs.diverged[k]
        if runs.bests[k] is not None:
            extra["best"] = runs.bests[k]
        results.append(TrainResult(config=config, history=runs.histories[k],
                                   checkpoint_path=path, checkpoint=checkpoint,
                                   wall_s=runs.wall, extra=extra))
    return results
