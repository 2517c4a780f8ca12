"""Cross-play of run directories, populations and checkpoints (``protocolscope crossplay``):
what reads them for :func:`protocolscope.analysis.crossplay.cross_play`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from protocolscope.analysis.crossplay import CrossPlay, cross_play
from protocolscope.errors import require
from protocolscope.runs.checkpoint import load_checkpoint
from protocolscope.runs.rundir import CHECKPOINT_FILE


def checkpoints_of(path: str | Path) -> list[tuple[str, Path]]:
    """(name, checkpoint) of a path: a checkpoint file; a run directory (its
    ``checkpoint.pt``); a population's or a sweep's directory (each run in it)."""
    path = Path(path)
    if path.is_file():
        return [(path.parent.name if path.name == CHECKPOINT_FILE else path.stem, path)]
    require(path.is_dir(), f"{path}: no such run directory or checkpoint")
    if (path / CHECKPOINT_FILE).is_file():
        return [(path.name, path / CHECKPOINT_FILE)]
    members = sorted(p for p in path.iterdir() if (p / CHECKPOINT_FILE).is_file())
    require(members, f"{path}: neither a run directory nor a population or sweep of runs "
                     f"(no {CHECKPOINT_FILE} in it or in its subdirectories)")
    return [(f"{path.name}/{p.name}", p / CHECKPOINT_FILE) for p in members]


def unique_names(names: Sequence[str]) -> list[str]:
    """``names`` in order, a name that repeats getting `` (2)``, `` (3)``, ..."""
    out, seen = [], {}
    for name in names:
        seen[name] = seen.get(name, 0) + 1
        out.append(name if seen[name] == 1 else f"{name} ({seen[name]})")
    return out


def crossplay_runs(paths: Sequence[str | Path], n_episodes: int = 1000, seed: int = 0,
                   compatible: float = 0.9) -> CrossPlay:
    """:func:`cross_play` of every run that ``paths`` name (:func:`checkpoints_of`), in
    order (:func:`unique_names`)."""
    found = [item for p in paths for item in checkpoints_of(p)]
    checkpoints = [load_checkpoint(p) for _, p in found]
    return cross_play(checkpoints, names=unique_names([n for n, _ in found]),
                      n_episodes=n_episodes, seed=seed, compatible=compatible)
