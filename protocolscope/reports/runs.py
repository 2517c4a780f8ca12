"""Protocols of whole runs: across runs (:func:`compare_runs`, ``protocolscope compare``),
over one run's snapshots (:func:`snapshot_timeline`, ``protocolscope timeline``) and as
tracked during training (:func:`read_tracked`, ``--track-metrics``).

These read run directories, checkpoints and ``.npz`` records (``protocolscope.runs.rundir``,
``protocolscope.execution.play.load_episodes``) and hand the episode records to
:mod:`protocolscope.analysis.compare` and :mod:`protocolscope.analysis.timeline`.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from protocolscope.analysis.compare import ProtocolClusters, cluster_protocols, compare_behaviour
from protocolscope.analysis.timeline import Timeline, protocol_timeline
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.execution.play import load_episodes, sample_episodes
from protocolscope.runs.checkpoint import load_checkpoint, read_checkpoint_file
from protocolscope.runs.rundir import CHECKPOINT_FILE, METRICS_FIELDS, SNAPSHOT_DIR, read_curve

_SNAPSHOT = re.compile(r"epoch(\d+)\.pt$")
#: a run's ``metrics.csv`` by column (the one runs reader,
#: :func:`protocolscope.runs.rundir.read_curve`)
run_curve = read_curve


def compare_runs(
    paths: Sequence[str | Path],
    n_episodes: int = 1000,
    seed: int = 0,
    names: Sequence[str] | None = None,
    **kwargs: Any,
) -> ProtocolClusters:
    """:func:`cluster_protocols` of checkpoints, run directories or ``.npz`` records.

    Each path is read with :func:`protocolscope.execution.play.load_episodes` (checkpoints are
    sampled greedily, ``n_episodes`` with ``seed``, on the held-out split).

    Parameters
    ----------
    paths : sequence of path
    n_episodes, seed : int
    names : sequence of str, optional
        Names of the records (default: each path's directory name, or file stem).
    **kwargs
        Passed on to :func:`cluster_protocols`.

    Returns
    -------
    ProtocolClusters
    """
    require(len(paths) >= 1, "compare_runs needs at least one path")
    if names is None:
        names = [_record_name(Path(p)) for p in paths]
    require(len(names) == len(paths), "one name per path")
    require(len(set(names)) == len(names), f"record names must differ, got {list(names)}")
    records = {n: load_episodes(p, n_episodes=n_episodes, seed=seed)
               for n, p in zip(names, paths, strict=True)}
    games = {ep.game for ep in records.values()}
    require(len(games) == 1, f"these records are of different games: {', '.join(sorted(games))}")
    clusters = cluster_protocols(records, **kwargs)
    eps = list(records.values())
    behaviour = {}
    for i in range(len(eps)):
        for j in range(i + 1, len(eps)):
            try:  # records read from .npz files need not be the same episodes
                behaviour[i, j] = compare_behaviour(eps[i], eps[j], seed=seed,
                                                    threshold=clusters.threshold)
            except ProtocolscopeError:
                continue
    return dataclasses.replace(clusters, behaviour=behaviour)


def _record_name(path: Path) -> str:
    if path.is_dir() or path.name == CHECKPOINT_FILE:
        return (path if path.is_dir() else path.parent).name
    return path.stem


def snapshot_files(run_dir: str | Path) -> list[tuple[int, Path]]:
    """``(epoch, path)`` of each snapshot of a run in epoch order (empty without any)."""
    found = []
    for path in sorted((Path(run_dir) / SNAPSHOT_DIR).glob("epoch*.pt")):
        match = _SNAPSHOT.search(path.name)
        if match:
            found.append((int(match.group(1)), path))
    return found


def snapshot_paths(run_dir: str | Path) -> list[tuple[int, Path]]:
    """``(epoch, path)`` of each snapshot of a run, and of its final checkpoint when that
    is later than the last snapshot, in epoch order."""
    run = Path(run_dir)
    require(run.is_dir(), f"{run}: no such run directory")
    found = snapshot_files(run)
    require(found, f"{run}: no snapshots (train with --snapshot-every N to keep them)")
    final = run / CHECKPOINT_FILE
    if final.is_file():
        epoch = int(read_checkpoint_file(final)["epoch"])
        if epoch > found[-1][0]:
            found.append((epoch, final))
    return found


def snapshot_timeline(
    run_dir: str | Path,
    n_episodes: int = 500,
    seed: int = 0,
    **kwargs: Any,
) -> Timeline:
    """:func:`protocol_timeline` of a run's snapshots (``--snapshot-every``).

    Each snapshot (and the final checkpoint, when later) is sampled greedily,
    ``n_episodes`` episodes with ``seed`` on the held-out split; the learning curve and
    the metrics tracked during training come from ``metrics.csv``.

    Parameters
    ----------
    run_dir : path
    n_episodes, seed : int
    **kwargs
        Passed on to :func:`protocol_timeline` (``thresholds``, ``fraction`` ...).

    Returns
    -------
    Timeline
    """
    records = [(epoch, sample_episodes(load_checkpoint(path), n_episodes=n_episodes, seed=seed))
               for epoch, path in snapshot_paths(run_dir)]
    return protocol_timeline(records, curve=read_curve(run_dir), tracked=read_tracked(run_dir),
                             **kwargs)


def formed_over_training(run_dir: str | Path, n_episodes: int = 500, seed: int = 0,
                         alpha: float = 0.01) -> tuple[list[int], list[Any], int | None]:
    """When a run's messages began to matter: :func:`protocol_formed` of each snapshot
    (and the final checkpoint), and the first epoch from which every later one is formed
    (None if the last is not).  Returns (epochs, their tests, that epoch)."""
    from protocolscope.analysis.causal import protocol_formed

    found = [(epoch, protocol_formed(load_checkpoint(path), n_episodes=n_episodes, seed=seed,
                                     alpha=alpha)) for epoch, path in snapshot_paths(run_dir)]
    epochs, tests = [e for e, _ in found], [r for _, r in found]
    since = None
    for epoch, test in reversed(found):
        if not test.formed:
            break
        since = epoch
    return epochs, tests, since


def run_formed(run_dir: str | Path, n_episodes: int = 1000, seed: int = 0,
               alpha: float = 0.01) -> Any:
    """:func:`protocol_formed` of a run directory's final checkpoint, on at most
    ``n_episodes`` episodes (the run's own ``eval_episodes`` if fewer); None for a run
    without a readable checkpoint or one that sends nothing (NoComm)."""
    from protocolscope.analysis.causal import protocol_formed

    path = Path(run_dir) / CHECKPOINT_FILE
    if not path.is_file():
        return None
    try:
        checkpoint = load_checkpoint(path)
    except ProtocolscopeError:
        return None
    if checkpoint.config.method == "nocomm":
        return None
    episodes = min(n_episodes, max(2, checkpoint.config.eval_episodes))
    return protocol_formed(checkpoint, n_episodes=episodes, seed=seed, alpha=alpha)


def read_tracked(run_dir: str | Path) -> dict[str, list[float]]:
    """The epochs and tracked columns of ``RUN/metrics.csv`` (NaN where a metric did not
    apply); {} for a run that tracked none."""
    curve = read_curve(run_dir)
    tracked = {k: v.tolist() for k, v in curve.items() if k not in METRICS_FIELDS}
    return {"epoch": curve["epoch"].tolist(), **tracked} if tracked else {}
