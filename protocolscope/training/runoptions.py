"""The options of a training run that are not its config: one typed record.

``protocolscope train``, ``protocolscope sweep``, :func:`protocolscope.sweep.run_sweep`
and every sweep backend pass the same few options to
:func:`protocolscope.training.loop.train`: how often to checkpoint, TensorBoard, the memory
override.  :class:`RunOptions` holds them once, with their defaults (written here and
nowhere else), checks them, and gives the CLI flags and the keyword arguments of
``train()``.  What one call does besides (resume, overwrite, quiet, a progress bar) are
``train()``'s own keyword arguments.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from protocolscope.errors import require

#: default bound on the wall time between two checkpoints: a crash loses at most this much
CHECKPOINT_SECONDS = 120.0


@dataclass(frozen=True)
class RunOptions:
    """How a run trains, beside its :class:`~protocolscope.config.TrainConfig`.

    Attributes
    ----------
    checkpoint_every : int
        Epochs between two checkpoints (rounded up to a multiple of ``eval_every``).
    checkpoint_seconds : float
        Wall seconds after which a checkpoint is written anyway.
    snapshot_every : int
        Keep an inference-only checkpoint every N epochs in ``snapshots/`` (0: off).
    tensorboard : bool
        Also write TensorBoard event files to ``RUN/tensorboard``.
    force : bool
        Train even when the estimated peak memory exceeds the available memory.
    track_metrics : str
        Comma-separated names of registered protocol metrics to measure at every
        evaluation into columns of ``RUN/metrics.csv`` ("": none;
        :mod:`protocolscope.analysis.tracking`).
    track_episodes : int
        Greedy held-out episodes each tracked measurement plays.
    """

    checkpoint_every: int = field(default=1000, metadata={
        "flag": "--checkpoint-every", "metavar": "N",
        "help": "checkpoint every N epochs (default: {default})"})
    checkpoint_seconds: float = field(default=CHECKPOINT_SECONDS, metadata={
        "flag": "--checkpoint-seconds", "metavar": "S",
        "help": "also checkpoint at least every S seconds of wall time (default: {default:g})"})
    snapshot_every: int = field(default=0, metadata={
        "flag": "--snapshot-every", "metavar": "N",
        "help": "also keep an inference-only checkpoint every N epochs in DIR/snapshots/ "
                "(0: off)"})
    tensorboard: bool = field(default=False, metadata={
        "flag": "--tensorboard",
        "help": "also write TensorBoard event files to DIR/tensorboard"})
    force: bool = field(default=False, metadata={
        "flag": "--force",
        "help": "train even if the estimated peak memory (of the runs held at once) exceeds "
                "the available memory"})
    track_metrics: str = field(default="", metadata={
        "flag": "--track-metrics", "metavar": "NAMES",
        "help": "at every evaluation, measure these protocol metrics (comma-separated: "
                "message_entropy, signalling_information, ...) on greedy episodes into "
                "columns of DIR/metrics.csv"})
    track_episodes: int = field(default=200, metadata={
        "flag": "--track-episodes", "metavar": "N",
        "help": "episodes each --track-metrics measurement plays (default: {default})"})

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """One line (:class:`~protocolscope.errors.ProtocolscopeError`) per bad value."""
        for name in ("checkpoint_every", "snapshot_every", "track_episodes"):
            value = getattr(self, name)
            low = 0 if name == "snapshot_every" else 1
            require(isinstance(value, int) and not isinstance(value, bool) and value >= low,
                    f"{name} must be a {'positive' if low else 'non-negative'} integer, "
                    f"got {value!r}")
        value = self.checkpoint_seconds
        require(isinstance(value, (int, float)) and not isinstance(value, bool)
                and math.isfinite(value) and value > 0,
                f"checkpoint_seconds must be a finite number > 0, got {value!r}")
        for name in ("tensorboard", "force"):
            require(isinstance(getattr(self, name), bool), f"{name} must be true or false")
        require(isinstance(self.track_metrics, str),
                f"track_metrics must be a comma-separated string, got {self.track_metrics!r}")

    def train_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :func:`protocolscope.training.loop.train` they stand for."""
        return {**dataclasses.asdict(self), "checkpoint_seconds": float(self.checkpoint_seconds)}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunOptions:
        return cls(**data)

    @classmethod
    def add_flags(cls, parser: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
        """One flag per field (defaults and help from the fields), ``skip`` left out."""
        for f in dataclasses.fields(cls):
            if f.name in skip:
                continue
            meta = f.metadata
            text = meta["help"].format(default=f.default)
            if f.type == "bool":
                parser.add_argument(meta["flag"], dest=f.name, action="store_true", help=text)
            else:
                kind = {"int": int, "str": str}.get(f.type, float)
                parser.add_argument(meta["flag"], dest=f.name, type=kind, default=f.default,
                                    metavar=meta["metavar"], help=text)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RunOptions:
        """The record of the flags :meth:`add_flags` defined (absent ones: the default)."""
        return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
                      if hasattr(args, f.name)})
