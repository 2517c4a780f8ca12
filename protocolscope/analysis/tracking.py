"""Chosen protocol metrics recorded as training goes (``--track-metrics NAMES``).

At every evaluation :func:`protocolscope.train.train` hands each run's network to a
:class:`MetricTracker`, which plays ``episodes`` greedy held-out episodes with it (the
evaluation's seed), measures the named metrics of the registry
(:data:`protocolscope.analysis.metrics.METRICS`) on that record, and appends one row to
``RUN/tracked_metrics.csv``: the epoch, then each result's value and its shuffled
baseline's mean.  Its columns are fixed by the first row (a metric that did not apply
then keeps an empty column; a key that appears later is left out).  A resumed run drops
the rows past its checkpoint, as ``metrics.csv`` does.  ``metrics.csv`` itself keeps its
fixed columns, which every reader and the resume rely on.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

from protocolscope.analysis.metrics import METRICS, protocol_metrics
from protocolscope.errors import require
from protocolscope.policy import Policy
from protocolscope.storage import append_line, atomic_write_text

#: the file of a run directory that holds the tracked metrics
TRACKED_FILE = "tracked_metrics.csv"


def parse_names(text: str) -> tuple[str, ...]:
    """``"a,b"`` -> ``("a", "b")``, each a registered metric (one line otherwise)."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in METRICS]
    require(not unknown, f"--track-metrics: unknown metric {', '.join(map(repr, unknown))}; "
                         f"choose from {', '.join(METRICS)}")
    return names


class MetricTracker:
    """Measures ``names`` on ``episodes`` greedy episodes of a network (module docstring)."""

    def __init__(self, names: tuple[str, ...], episodes: int = 200, n_shuffles: int = 5):
        require(isinstance(episodes, int) and episodes > 0,
                f"--track-episodes must be a positive integer, got {episodes!r}")
        self.names, self.episodes, self.n_shuffles = names, episodes, n_shuffles

    def measure(self, config: Any, net: Any, game: Any, seed: int) -> dict[str, float]:
        """Each metric's value and baseline mean (``KEY`` and ``KEY:baseline``); NaN where
        it does not apply."""
        from protocolscope.play import play, record_episodes

        policy = Policy(actor=net, game=game, method=config.method,
                        dru=config.make_dru("discrete"), name="training")
        was_training = net.training
        try:
            record = record_episodes(policy, play(policy, self.episodes, seed=seed,
                                                  record=True), config.game, {"seed": seed})
        finally:
            net.train(was_training)
        found = protocol_metrics(record, n_shuffles=self.n_shuffles, seed=seed,
                                 metrics=self.names)
        row = {key: math.nan for key in found.skipped}
        for key, result in found.results.items():
            row[key] = result.value
            row[f"{key}:baseline"] = result.baseline_mean
        return row

    @staticmethod
    def append(out: Path, epoch: int, values: dict[str, float]) -> None:
        """One row of ``out/tracked_metrics.csv`` (the header with the first)."""
        path = Path(out) / TRACKED_FILE
        if path.is_file() and path.stat().st_size:
            with open(path, encoding="utf-8") as fh:
                columns = next(csv.reader(fh))[1:]
        else:
            columns = list(values)
            atomic_write_text(path, ",".join(["epoch", *columns]) + "\n")
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(
            [epoch] + ["" if not math.isfinite(values.get(c, math.nan))
                       else f"{values[c]:.9g}" for c in columns])
        append_line(path, buf.getvalue())


def truncate(out: Path, epoch: int) -> None:
    """Drop the rows of ``out/tracked_metrics.csv`` past ``epoch`` (a resume)."""
    path = Path(out) / TRACKED_FILE
    if not path.is_file():
        return
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    kept = lines[:1] + [line for line in lines[1:]
                        if line.strip() and int(line.split(",", 1)[0]) <= epoch]
    atomic_write_text(path, "".join(kept))


def read_tracked(run_dir: str | Path) -> dict[str, list[float]]:
    """``RUN/tracked_metrics.csv`` as columns (empty values as NaN); {} without it."""
    path = Path(run_dir) / TRACKED_FILE
    if not path.is_file():
        return {}
    with open(path, encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    return {k: [float(r[k]) if r[k] not in ("", None) else math.nan for r in rows]
            for k in rows[0]}
