"""Checkpoints: one ``torch.save`` file of tensors, numbers and strings only.

Loading uses ``torch.load(weights_only=True)``: nothing in a checkpoint can run
code.  Layout (format version 1)::

    format            "protocolscope-checkpoint"
    format_version    1
    config            TrainConfig as JSON text
    model             state dict of the online C-Net
    target, optimizer state dicts (absent in an exported, inference-only file)
    epoch             epochs trained
    rng               torch.Generator state of the run (resume)
    partial           sums of loss and reward since the last evaluation, and their count
                      (resume; absent in files from before it, which are at an evaluation)
    wall_s            training wall time so far
    best              the best validation evaluation so far: epoch, valid_reward,
                      valid_normalised (in best.pt: the one it was chosen at; absent
                      without validation and in files from before it)
    version, git_revision, saved_at
"""

from __future__ import annotations

import json
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from protocolscope.config import TrainConfig
from protocolscope.errors import ProtocolscopeError
from protocolscope.games import Game
from protocolscope.model.cnet import CNet
from protocolscope.model.network import build_network
from protocolscope.runs.storage import atomic_torch_save, git_revision
from protocolscope.version import __version__

FORMAT = "protocolscope-checkpoint"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)


@dataclass
class Checkpoint:
    """A loaded checkpoint: its config, its game and its network (in eval mode).

    A plain record: :func:`protocolscope.execution.evaluate.evaluate` evaluates one and
    :func:`protocolscope.interop.agents.decentralised_agents` splits it into agents.
    """

    path: Path
    config: TrainConfig
    game: Game
    net: CNet
    epoch: int
    meta: dict[str, Any] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict, repr=False)


def save_checkpoint(
    path: str | Path,
    config: TrainConfig,
    net: CNet,
    epoch: int,
    *,
    target: CNet | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    generator: torch.Generator | None = None,
    wall_s: float = 0.0,
    partial: dict[str, Any] | None = None,
    best: dict[str, Any] | None = None,
) -> None:
    """Write a checkpoint atomically; without target/optimizer/generator it is inference-only.

    ``partial`` holds the training loop's sums since its last evaluation (a checkpoint
    taken between two evaluations), so that a resumed run logs the same next row;
    ``best`` the validation record (module docstring).
    """
    data: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config.to_json(),
        "model": net.state_dict(),
        "epoch": int(epoch),
        "wall_s": float(wall_s),
        "version": __version__,
        "git_revision": git_revision(),
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if target is not None:
        data["target"] = target.state_dict()
    if optimizer is not None:
        data["optimizer"] = optimizer.state_dict()
    if generator is not None:
        data["rng"] = generator.get_state()
    if partial is not None:
        data["partial"] = partial
    if best is not None:
        data["best"] = dict(best)
    atomic_torch_save(path, _on_cpu(data))


def _on_cpu(obj: Any) -> Any:
    """``obj`` with every tensor on the CPU (a CUDA run's file loads anywhere)."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        out = type(obj)((k, _on_cpu(v)) for k, v in obj.items())
        if hasattr(obj, "_metadata"):  # a state_dict's module versions
            out._metadata = obj._metadata
        return out
    if isinstance(obj, (list, tuple)):
        return type(obj)(_on_cpu(v) for v in obj)
    return obj


def read_checkpoint_file(path: str | Path) -> dict[str, Any]:
    """The raw dict of a checkpoint file, after every safety and format check."""
    path = Path(path)
    if not path.is_file():
        raise ProtocolscopeError(f"{path}: no such checkpoint file")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":  # torch.save writes a zip archive
        raise ProtocolscopeError(f"{path}: not a protocolscope checkpoint (not a torch file)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ProtocolscopeError(
            f"{path}: refused: the file holds objects other than tensors and plain data "
            "(possibly code); nothing in it was run"
        ) from None
    except Exception as err:  # torch.load raises many types on a damaged or foreign file
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ProtocolscopeError(
            f"{path}: not a readable checkpoint (truncated or corrupt: {msg[:120]})"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ProtocolscopeError(f"{path}: not a protocolscope checkpoint")
    version = data.get("format_version")
    if version not in SUPPORTED_VERSIONS:
        raise ProtocolscopeError(
            f"{path}: checkpoint format version {version!r} is not supported "
            f"(this protocolscope reads {', '.join(map(str, SUPPORTED_VERSIONS))})"
        )
    for key in ("config", "model", "epoch"):
        if key not in data:
            raise ProtocolscopeError(f"{path}: checkpoint is missing {key!r}")
    return data


def initial_weights(path: str | Path, config: TrainConfig, game: Game,
                    base: dict[str, Any] | None = None) -> dict[str, Any]:
    """The network ``state_dict`` of the checkpoint at ``path``, checked to fit the network
    that ``config`` builds for ``game`` (``init_from``), or a one-line error.  With
    ``config.init_grow`` the checkpoint may have fewer agents and days
    (:func:`grown_weights`); what it lacks comes from ``base``, the run's own initial
    weights (default: a network built here)."""
    data = read_checkpoint_file(path)
    net = build_network(config, game)
    if config.init_grow:
        if base is not None:
            net.load_state_dict(base)
        return grown_weights(data, path, net)
    _load_weights(net, data, f"{path}: its weights do not fit this run's network",
                  "; init_from needs the same game, method, hidden size and sharing "
                  "(--init-grow: fewer agents or days)")
    return data["model"]


def grown_weights(data: dict[str, Any], path: str | Path, net: CNet) -> dict[str, Any]:
    """``net``'s ``state_dict`` with the weights of a checkpoint of the same game for
    fewer agents or fewer days copied in (``init_grow``, docs/learners.md): every weight
    of the same shape; the checkpoint's rows of the agent lookup (the added agents keep
    ``net``'s rows); and each per-step batch norm statistic for the checkpoint's days,
    its last day's for the added days.  Anything else that differs is a one-line error."""
    from protocolscope.model.cnet import StepBatchNorm

    old = data["model"]
    old_config = checkpoint_config(data, path)
    old_net = build_network(old_config, old_config.make_game())
    old_spec, spec = old_net.spec, net.spec
    fail = f"{path}: init_grow cannot grow this checkpoint into this run's network"
    if old_spec.groups != 1 or spec.groups != 1:
        raise ProtocolscopeError(f"{fail} (it grows shared networks only, not -NS ones)")
    if old_spec.n_agents > spec.n_agents:
        raise ProtocolscopeError(f"{fail} (the checkpoint has {old_spec.n_agents} agents, "
                                 f"more than this run's {spec.n_agents})")
    per_step = {f"{name}.{b}" for name, m in net.named_modules()
                if isinstance(m, StepBatchNorm) for b in ("running_mean", "running_var")}
    grown = {k: v.clone() for k, v in net.state_dict().items()}
    for key, new in grown.items():
        had = old.get(key)
        if not isinstance(had, torch.Tensor):
            raise ProtocolscopeError(f"{fail} (the checkpoint has no {key})")
        if key == "lookup":
            _grow_lookup(new, had, old_net, net, fail)
        elif key in per_step and had.shape[1:] == new.shape[1:] and len(had) <= len(new):
            new[:len(had)] = had
            new[len(had):] = had[-1]
        elif had.shape == new.shape:
            new.copy_(had)
        else:
            raise ProtocolscopeError(f"{fail} ({key}: {tuple(had.shape)} into "
                                     f"{tuple(new.shape)}; it grows agents and days only)")
    return grown


def _grow_lookup(new: torch.Tensor, had: torch.Tensor, old_net: CNet, net: CNet,
                 fail: str) -> None:
    """The lookup table's sections (``CNet.lookup_offsets``), each copied whole, but for
    the agent section, whose rows for ``old_net``'s agents are copied."""
    if had.shape != old_net.lookup.shape or had.shape[1:] != new.shape[1:]:
        raise ProtocolscopeError(f"{fail} (lookup: {tuple(had.shape)} into "
                                 f"{tuple(new.shape)}; it grows agents and days only)")
    old_sections = _sections(old_net)
    for name, (start, size) in _sections(net).items():
        old_start, old_size = old_sections.get(name, (0, None))
        if old_size != size and not (name == "agent" and old_size is not None):
            raise ProtocolscopeError(f"{fail} (its {name} inputs: {old_size} rows, this "
                                     f"run's {size}; it grows agents and days only)")
        new[start:start + old_size] = had[old_start:old_start + old_size]


def _sections(net: CNet) -> dict[str, tuple[int, int]]:
    """Each input of ``net``'s lookup table: (first row, rows)."""
    starts = sorted(net.lookup_offsets.values()) + [net.vocab]
    return {name: (start, starts[starts.index(start) + 1] - start)
            for name, start in net.lookup_offsets.items()}


def _load_weights(net: CNet, data: dict[str, Any], problem: str, hint: str = "") -> None:
    """``net`` <- ``data["model"]``; a mismatch is one line: ``problem (detail)hint``."""
    try:
        net.load_state_dict(data["model"])
    except (RuntimeError, KeyError, TypeError) as err:
        lines = str(err).strip().splitlines()
        detail = lines[1].strip() if len(lines) > 1 else (lines[0] if lines else "")
        raise ProtocolscopeError(f"{problem} ({detail[:160]}){hint}") from None


def checkpoint_config(data: dict[str, Any], path: str | Path) -> TrainConfig:
    """The validated :class:`TrainConfig` of a checkpoint read by :func:`read_checkpoint_file`;
    anything wrong with it (not JSON, NaN, a string for a number) is one line naming ``path``."""
    try:
        config = data["config"]
        fields = json.loads(config) if isinstance(config, str) else config
        if not isinstance(fields, dict):
            raise TypeError(f"a {type(fields).__name__}, not a table of fields")
        return TrainConfig.from_dict(fields)
    except (ValueError, TypeError) as err:  # ProtocolscopeError is a ValueError
        raise ProtocolscopeError(f"{path}: checkpoint config is not valid ({err})") from None


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Load a checkpoint for evaluation and analysis (network in eval mode)."""
    path = Path(path)
    data = read_checkpoint_file(path)
    config = checkpoint_config(data, path)
    game = config.make_game()
    net = build_network(config, game)
    _load_weights(net, data, f"{path}: weights do not match the checkpoint's config")
    net.eval()
    meta = {k: data.get(k) for k in ("version", "git_revision", "saved_at", "wall_s", "best")}
    return Checkpoint(path=path, config=config, game=game, net=net,
                      epoch=int(data["epoch"]), meta=meta, raw=data)
