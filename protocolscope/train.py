"""The training loop: CleanRL-style, one readable function.

``train(config, out_dir)`` writes ``out_dir/config.json``, ``out_dir/run.json``
(package version, git revision, command; a resumed run lists every sitting under
``segments``), ``out_dir/metrics.csv`` (one row per
evaluation) and ``out_dir/checkpoint.pt`` (periodically and at the end, always
atomically).  ``resume=True`` continues from the last checkpoint exactly.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

import protocolscope
from protocolscope.checkpoint import Checkpoint, read_checkpoint_file, save_checkpoint
from protocolscope.config import TrainConfig
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.evaluate import evaluate_network
from protocolscope.learner import Learner
from protocolscope.storage import atomic_write_text, git_revision

METRICS_FIELDS = ("epoch", "wall_s", "train_reward", "test_reward", "test_normalised", "loss")
#: evaluation episodes come from their own generator, so evaluating never changes training
EVAL_SEED_OFFSET = 1_000_003
RUN_FILES = ("checkpoint.pt", "metrics.csv", "config.json")


class TrainingDiverged(ProtocolscopeError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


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
        [row["epoch"]] + [f"{row[k]:.9g}" for k in METRICS_FIELDS[1:]]
    )
    return buf.getvalue()


def _append_line(path: Path, line: str) -> None:
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(line)
        fh.flush()
        os.fsync(fh.fileno())


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """Rows of a ``metrics.csv``; a torn last line (a crash mid-write) is dropped."""
    rows = []
    with open(path, encoding="utf-8") as fh:
        for rec in csv.DictReader(fh):
            try:
                row = {k: float(rec[k]) for k in METRICS_FIELDS}
            except (TypeError, ValueError, KeyError):
                continue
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


def _prepare_dir(out: Path, resume: bool, overwrite: bool) -> None:
    require(not (resume and overwrite), "choose one of --resume and --overwrite")
    if out.exists() and not out.is_dir():
        raise ProtocolscopeError(f"output path {out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ProtocolscopeError(f"cannot create output directory {out}: {err.strerror}") from None
    require(os.access(out, os.W_OK), f"output directory {out} is not writable")
    existing = [f for f in RUN_FILES if (out / f).exists()]
    if resume:
        require((out / "checkpoint.pt").exists(), f"{out}: nothing to resume (no checkpoint.pt)")
    elif existing and not overwrite:
        raise ProtocolscopeError(
            f"{out} already holds a run ({', '.join(existing)}); "
            "use --resume to continue it or --overwrite to replace it"
        )
    elif overwrite:
        for f in existing:
            (out / f).unlink()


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
) -> TrainResult:
    """Train ``config``; with ``out_dir`` write the run's files there (module docstring).

    ``checkpoint_every`` (epochs) is rounded up to a multiple of ``eval_every``;
    a checkpoint is also written at the end.  ``snapshot_every`` (epochs, 0: off) also
    keeps an inference-only checkpoint of every evaluation whose epoch is a multiple of
    it, as ``out_dir/snapshots/epoch<NNNNNNN>.pt``, to analyse the protocol over
    training.  ``progress`` shows a tqdm bar (default:
    only when stderr is a terminal and not ``quiet``).  ``tensorboard`` also logs the
    metrics.csv scalars to TensorBoard event files in ``out_dir/tensorboard``.
    """
    config.validate()
    require(isinstance(checkpoint_every, int) and checkpoint_every > 0,
            f"checkpoint_every must be a positive integer, got {checkpoint_every!r}")
    require(isinstance(snapshot_every, int) and snapshot_every >= 0,
            f"snapshot_every must be a non-negative integer, got {snapshot_every!r}")
    require(not snapshot_every or out_dir is not None, "snapshots need an output directory")
    out = Path(out_dir) if out_dir is not None else None
    summary_writer = _summary_writer_class() if tensorboard else None
    if out is not None:
        _prepare_dir(out, resume, overwrite)
    else:
        require(not resume, "resume needs an output directory")
        require(not tensorboard, "tensorboard needs an output directory")

    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)  # network initialisation
    game = config.make_game()
    learner = Learner(config, game)
    gen = torch.Generator().manual_seed(config.seed)
    start_epoch, wall_before, history = 0, 0.0, []

    if out is not None and resume:
        data = read_checkpoint_file(out / "checkpoint.pt")
        saved = TrainConfig.from_dict(json.loads(data["config"]))
        # a resumed run may be given more epochs; everything else must match
        same = dataclasses.replace(saved, epochs=config.epochs) == config
        require(same, f"{out}: --resume with a different config than the saved run "
                      "(only --epochs may change)")
        require(int(data["epoch"]) <= config.epochs,
                f"{out}: the saved run is at epoch {data['epoch']}, past --epochs {config.epochs}")
        require("optimizer" in data and "rng" in data,
                f"{out / 'checkpoint.pt'}: an inference-only checkpoint cannot be resumed")
        learner.net.load_state_dict(data["model"])
        learner.target.load_state_dict(data["target"])
        learner.optimizer.load_state_dict(data["optimizer"])
        gen.set_state(data["rng"])
        start_epoch, wall_before = int(data["epoch"]), float(data["wall_s"])
        if (out / "metrics.csv").exists():
            history = [r for r in read_metrics(out / "metrics.csv") if r["epoch"] <= start_epoch]
    if out is not None:
        atomic_write_text(out / "config.json", config.to_json() + "\n")
        record = {
            "version": protocolscope.__version__,
            "git_revision": git_revision(),
            "command": sys.argv,
            "seed": config.seed,
            "torch": torch.__version__,
            "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "resumed_from_epoch": start_epoch if resume else None,
            "data": game.data.source if hasattr(game, "data") else None,
        }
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

        bar = tqdm(total=config.epochs, initial=start_epoch, desc=f"{config.game}/{config.method}",
                   unit="ep", dynamic_ncols=True, leave=False)
    eval_seed = config.seed + EVAL_SEED_OFFSET
    t0 = time.perf_counter()
    loss_sum = torch.zeros(())
    reward_sum = torch.zeros(())
    count = 0
    ckpt_path = out / "checkpoint.pt" if out is not None else None
    writer = None
    if summary_writer is not None:  # a resumed run drops the events logged after its checkpoint
        writer = summary_writer(str(out / "tensorboard"), purge_step=start_epoch + 1)

    def save(epoch: int, wall: float) -> None:
        if ckpt_path is not None:
            save_checkpoint(ckpt_path, config, learner.net, epoch, target=learner.target,
                            optimizer=learner.optimizer, generator=gen, wall_s=wall)

    wall = wall_before
    for epoch in range(start_epoch, config.epochs):
        if epoch > 0 and epoch % config.target_update == 0:
            learner.sync_target()
        loss, reward = learner.train_epoch(gen)
        loss_sum += loss
        reward_sum += reward
        count += 1
        done = epoch + 1
        if done % config.eval_every and done != config.epochs:
            continue
        mean_loss = float(loss_sum) / count
        if not math.isfinite(mean_loss):
            where = f"; the last good checkpoint is {ckpt_path}" if ckpt_path else ""
            raise TrainingDiverged(
                f"training diverged: loss is {mean_loss} at epoch {done}{where}"
            )
        ev = evaluate_network(learner.net, game, config.method, learner.dru,
                              episodes=config.eval_episodes, seed=eval_seed)
        wall = wall_before + time.perf_counter() - t0
        row = {"epoch": done, "wall_s": wall, "train_reward": float(reward_sum) / count,
               "test_reward": ev["mean_reward"], "test_normalised": ev["normalised_reward"],
               "loss": mean_loss}
        history.append(row)
        loss_sum.zero_()
        reward_sum.zero_()
        count = 0
        if out is not None:
            _append_line(out / "metrics.csv", _metrics_line(row))
            if done % every == 0 or done == config.epochs:
                save(done, wall)
            if snapshot_every and done % snapshot_every == 0:
                (out / "snapshots").mkdir(exist_ok=True)
                save_checkpoint(out / "snapshots" / f"epoch{done:07d}.pt", config, learner.net,
                                done, wall_s=wall)
        if writer is not None:
            for key in METRICS_FIELDS[1:]:
                writer.add_scalar(key, row[key], done)
            writer.flush()
        if bar is not None:
            bar.update(done - bar.n)
            bar.set_postfix(test=f"{ev['normalised_reward']:.3f}", loss=f"{mean_loss:.3g}")
    if bar is not None:
        bar.close()
    if writer is not None:
        writer.close()
    learner.net.eval()
    checkpoint = Checkpoint(path=ckpt_path or Path("<memory>"), config=config, game=game,
                            net=learner.net, epoch=config.epochs,
                            meta={"version": protocolscope.__version__,
                                  "git_revision": git_revision(), "wall_s": wall})
    return TrainResult(config=config, history=history, checkpoint_path=ckpt_path,
                       checkpoint=checkpoint, wall_s=wall, extra={"learner": learner})
