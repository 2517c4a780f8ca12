"""Training callbacks: what the loop does at its events, beside training itself.

:func:`protocolscope.training.loop.train` calls every callback's hooks in the order of
:func:`default_callbacks`: the metric tracker, then those the caller passes
(``train(..., callbacks=[...])``), then ``metrics.csv``, ``best.pt``, snapshots,
TensorBoard and the progress bar.  docs/learners.md, "Callbacks", has an example.

``run`` is the loop's :class:`~protocolscope.training.loop.Runs`: the S >= 1 runs of one
configuration (``run.configs``, ``run.outs``, ``run.game``, ``run.learner``,
``run.histories``, ``run.bests``, ``run.alive``).  Setting ``run.stop_training = True``
ends the loop after the current epoch: it writes each run's checkpoint and returns
normally (``--resume`` continues from there).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

from protocolscope.errors import require
from protocolscope.runs import rundir
from protocolscope.runs.checkpoint import save_checkpoint
from protocolscope.training.runoptions import RunOptions

#: one row of ``metrics.csv`` per run (None for a run that has stopped)
Rows = list[dict[str, Any] | None]


class Callback:
    """The hooks of the training loop; a subclass overrides any of them."""

    def on_train_start(self, run: Any) -> None:
        """Before the first epoch of this sitting (``run.epoch`` epochs already done)."""

    def on_epoch_end(self, run: Any, epoch: int) -> None:
        """After epoch ``epoch`` (1-based: the number of epochs done) took its update."""

    def on_evaluation(self, run: Any, rows: Rows) -> None:
        """After an evaluation: ``rows[k]`` is run k's new row (epoch, losses, rewards;
        a callback may add columns to it)."""

    def on_checkpoint(self, run: Any, epoch: int) -> None:
        """After every live run's ``checkpoint.pt`` at ``epoch`` is written."""

    def on_train_end(self, run: Any) -> None:
        """When the loop ends, however it ends (finished, stopped, diverged)."""


class MetricTracker(Callback):
    """``--track-metrics``: each live run's protocol metrics measured at every evaluation
    (:class:`protocolscope.analysis.tracking.MetricTracker`), into its row."""

    def __init__(self, names: str, episodes: int, seed_offset: int) -> None:
        from protocolscope.analysis.tracking import MetricTracker as Measure
        from protocolscope.analysis.tracking import parse_names

        parsed = parse_names(names)
        fixed = sorted(set(parsed) & set(rundir.METRICS_FIELDS))
        require(not fixed, f"--track-metrics: {', '.join(fixed)} is a column of metrics.csv "
                           "already; register the metric under another name")
        self.measure, self.seed_offset = Measure(parsed, episodes), seed_offset

    def on_evaluation(self, run: Any, rows: Rows) -> None:
        for k, row in enumerate(rows):
            if row is None or run.outs[k] is None:
                continue
            config = run.configs[k]
            row.update(self.measure.measure(config, run.learner.member_network(k), run.game,
                                            config.seed + self.seed_offset))


class MetricsFile(Callback):
    """Each row appended to its run's ``metrics.csv`` (docs/rundir.md)."""

    def on_evaluation(self, run: Any, rows: Rows) -> None:
        for row, out in zip(rows, run.outs, strict=True):
            if row is not None and out is not None:
                rundir.append_metrics(out, row)


class BestCheckpoint(Callback):
    """``best.pt``: the network of the best validation so far (strictly better: the first
    of equals stays), and ``run.bests`` that the checkpoints record."""

    def on_evaluation(self, run: Any, rows: Rows) -> None:
        for k, row in enumerate(rows):
            if row is None or "valid_normalised" not in row:
                continue
            best = run.bests[k]
            if best is not None and row["valid_normalised"] <= best["valid_normalised"]:
                continue
            run.bests[k] = {key: row[key] for key in ("epoch", *rundir.OPTIONAL_METRICS)}
            out = run.outs[k]
            if out is not None:  # before the checkpoint that records it
                save_checkpoint(out / rundir.BEST_FILE, run.configs[k], run.member(k)[0],
                                row["epoch"], wall_s=row["wall_s"], best=run.bests[k])


class Snapshots(Callback):
    """``--snapshot-every N``: an inference-only checkpoint every N epochs, in
    ``RUN/snapshots/``."""

    def __init__(self, every: int) -> None:
        self.every = every

    def on_evaluation(self, run: Any, rows: Rows) -> None:
        for k, row in enumerate(rows):
            out = run.outs[k]
            if row is None or out is None or row["epoch"] % self.every:
                continue
            save_checkpoint(rundir.snapshot_path(out, row["epoch"]), run.configs[k],
                            run.member(k)[0], row["epoch"], wall_s=row["wall_s"])


class TensorBoard(Callback):
    """``--tensorboard``: each row's scalars in ``RUN/tensorboard``."""

    def __init__(self, writer_class: Any) -> None:
        self.writer_class, self.writers = writer_class, []

    def on_train_start(self, run: Any) -> None:
        self.writers = [rundir.open_summary_writer(self.writer_class, out, run.epoch + 1)
                        for out in run.outs]

    def on_evaluation(self, run: Any, rows: Rows) -> None:
        for row, writer in zip(rows, self.writers, strict=True):
            if row is not None:
                rundir.log_scalars(writer, row)

    def on_train_end(self, run: Any) -> None:
        for writer in self.writers:
            writer.close()


class ProgressBar(Callback):
    """A tqdm bar of the epochs, with the first live run's test reward and loss."""

    def __init__(self) -> None:
        self.bar = None

    def on_train_start(self, run: Any) -> None:
        from tqdm import tqdm

        config = run.configs[0]
        what = f"{config.game}/{config.method}" + (f" x{run.size}" if run.size > 1 else "")
        self.bar = tqdm(total=config.epochs, initial=run.epoch, desc=what, unit="ep",
                        dynamic_ncols=True, leave=False)

    def on_evaluation(self, run: Any, rows: Rows) -> None:
        first = next(row for row in rows if row is not None)
        self.bar.update(first["epoch"] - self.bar.n)
        self.bar.set_postfix(test=f"{first['test_normalised']:.3f}", loss=f"{first['loss']:.3g}")

    def on_train_end(self, run: Any) -> None:
        self.bar.close()


def default_callbacks(options: RunOptions, has_out: bool, quiet: bool, progress: bool | None,
                      eval_seed_offset: int, user: Sequence[Callback] = ()) -> list[Callback]:
    """Every callback of a run, in the order they run: those that measure first (the
    metric tracker, on the test episodes of seed + ``eval_seed_offset``, then the
    caller's ``user`` callbacks), so that the columns they add go into the row that
    ``metrics.csv`` gets; then those that write what ``options`` ask for."""
    callbacks: list[Callback] = []
    if options.track_metrics:
        callbacks.append(MetricTracker(options.track_metrics, options.track_episodes,
                                       eval_seed_offset))
    callbacks.extend(user)
    if has_out:
        callbacks.append(MetricsFile())
    callbacks.append(BestCheckpoint())
    if options.snapshot_every:
        callbacks.append(Snapshots(options.snapshot_every))
    if options.tensorboard:
        callbacks.append(TensorBoard(rundir.summary_writer_class()))
    show = (not quiet and sys.stderr.isatty()) if progress is None else progress
    if show:
        callbacks.append(ProgressBar())
    return callbacks
