"""Learning curves of many runs: mean +- std over seeds, one band per configuration.

:func:`plot_runs` reads each run directory's ``metrics.csv`` and ``config.json``
(a sweep directory stands for its run subdirectories), groups the runs whose configs
differ only by ``seed`` (and ``threads``, which changes no result), and draws one
band per group, labelled by the fields that differ between the groups.  The figure
is a matplotlib ``Figure`` built without pyplot.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocolscope.config import format_value
from protocolscope.errors import require
from protocolscope.runs.rundir import (
    METRICS_FIELDS,
    METRICS_FILE,
    expand_run_dirs,
    read_config,
    read_metrics,
)
from protocolscope.runs.storage import atomic_save_figure

METRICS = METRICS_FIELDS[1:]
#: config fields that do not make two runs different configurations
IGNORED_FIELDS = ("seed", "threads", "valid_episodes")  # validation changes no training


@dataclass(frozen=True)
class RunCurve:
    path: Path
    config: dict[str, Any]
    rows: list[dict[str, float]]


@dataclass(frozen=True)
class CurveGroup:
    """The runs of one configuration: ``mean`` and ``std`` over seeds at ``epochs``."""

    label: str
    runs: tuple[RunCurve, ...]
    epochs: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    @property
    def seeds(self) -> list[int]:
        return sorted(run.config.get("seed", 0) for run in self.runs)


@dataclass(frozen=True)
class Plot:
    figure: Any
    groups: tuple[CurveGroup, ...]
    skipped: tuple[Path, ...]  # run directories without any value of the metric yet


def load_run(path: str | Path) -> RunCurve:
    """A run directory's config (as saved) and ``metrics.csv`` rows."""
    path = Path(path)
    return RunCurve(path=path, config=read_config(path),
                    rows=read_metrics(path / METRICS_FILE))


def group_runs(runs: list[RunCurve], metric: str = "test_normalised") -> list[CurveGroup]:
    """Group runs by config less :data:`IGNORED_FIELDS`; mean/std over the common epochs."""
    keyed: dict[str, list[RunCurve]] = {}
    for run in runs:
        key = json.dumps({k: v for k, v in run.config.items() if k not in IGNORED_FIELDS},
                         sort_keys=True)
        keyed.setdefault(key, []).append(run)
    configs = [json.loads(k) for k in keyed]
    fields = sorted({f for c in configs for f in c})
    differing = [f for f in fields if len({json.dumps(c.get(f)) for c in configs}) > 1]
    groups = []
    for config, members in zip(configs, keyed.values(), strict=True):
        if differing:
            label = ", ".join(f"{f}={format_value(config.get(f))}" for f in differing)
        else:
            label = f"{config.get('game')}/{config.get('method')}"
        common = set.intersection(*({r["epoch"] for r in run.rows} for run in members))
        epochs = np.array(sorted(common))
        values = np.array([[r[metric] for r in run.rows if r["epoch"] in common]
                           for run in members]).reshape(len(members), len(epochs))
        groups.append(CurveGroup(label=label, runs=tuple(members), epochs=epochs,
                                 mean=values.mean(0),  # the sample std, ddof = 1
                                 std=(values.std(0, ddof=1) if len(members) > 1
                                      else np.zeros(len(epochs)))))
    return groups


def plot_runs(paths: Iterable[str | Path], metric: str = "test_normalised") -> Plot:
    """Mean +- std bands over seeds of ``metric`` for the runs (or sweeps) at ``paths``."""
    from matplotlib.figure import Figure

    runs = [load_run(p) for p in expand_run_dirs(paths)]
    tracked = {k for run in runs for r in run.rows for k in r} - set(METRICS_FIELDS)
    require(metric in METRICS or metric in tracked,
            f"unknown metric {metric!r}; choose one of {', '.join(METRICS)}"
            + (f" or a tracked one: {', '.join(sorted(tracked))}" if tracked else ""))

    def has(row: dict[str, float]) -> bool:  # a tracked metric that did not apply is NaN
        return metric in row and math.isfinite(row[metric])

    # a run from before validation (or with valid_episodes = 0) has no valid_* values
    skipped = tuple(run.path for run in runs if not any(has(r) for r in run.rows))
    runs = [RunCurve(run.path, run.config, [r for r in run.rows if has(r)])
            for run in runs if run.path not in skipped]
    require(runs, f"none of the runs has a {metric} value yet (no evaluation in any "
                  "metrics.csv, or none with that column)")
    groups = group_runs(runs, metric)
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for group in groups:
        n = len(group.runs)
        (line,) = ax.plot(group.epochs, group.mean,
                          label=f"{group.label} ({n} seed{'s' if n != 1 else ''})")
        ax.fill_between(group.epochs, group.mean - group.std, group.mean + group.std,
                        color=line.get_color(), alpha=0.2, linewidth=0)
    games = sorted({str(run.config.get("game")) for run in runs})
    ax.set(xlabel="epoch", ylabel=metric, title=", ".join(games))
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small" if len(groups) <= 8 else "x-small")
    return Plot(figure=fig, groups=tuple(groups), skipped=skipped)


def save_figure(fig: Any, path: str | Path, dpi: int = 120) -> None:
    """Render ``fig`` (format from the file name) and write it atomically."""
    atomic_save_figure(fig, path, dpi=dpi)
