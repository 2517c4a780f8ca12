"""Recorded episodes: the one record every protocol analysis reads.

:func:`sample_episodes` rolls a checkpoint's policy out greedily (epsilon = 0) and
returns an :class:`Episodes` of numpy arrays over (episode E, step T, agent n).
Steps after an episode ended hold zeros and ``alive`` is False there.

``messages_raw`` is what the network emitted before the channel: for DIAL the
real-valued message output ``m`` (the DRU's input); for RIAL the message it chose,
as bits (RIAL has no real-valued message); for NoComm zeros.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

import protocolscope
from protocolscope.dru import DRU
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.evaluate import check_rollout_request
from protocolscope.rollout import rollout
from protocolscope.storage import atomic_write_bytes

if TYPE_CHECKING:
    from protocolscope.checkpoint import Checkpoint

ARRAYS = ("actions", "messages", "messages_raw", "received", "q_values", "rewards", "alive")
EPISODES_FORMAT = "protocolscope-episodes"


@dataclass
class Episodes:
    """Greedy episodes of one checkpoint (see the module docstring for each array)."""

    game: str
    game_options: dict[str, Any]
    method: str
    actions: np.ndarray  # (E, T, n) int64
    messages: np.ndarray  # (E, T, n, bits) uint8, as sent (0/1)
    messages_raw: np.ndarray  # (E, T, n, bits) float32, before the channel
    received: np.ndarray  # (E, T, n, bits) float32, what each agent received
    q_values: np.ndarray  # (E, T, n, |U|) float32
    rewards: np.ndarray  # (E, T) float32
    alive: np.ndarray  # (E, T) bool: the step happened
    state: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        return int(self.actions.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.actions.shape[1])

    @property
    def n_agents(self) -> int:
        return int(self.actions.shape[2])

    @property
    def episode_reward(self) -> np.ndarray:
        return self.rewards.sum(axis=1)

    def require_game(self, *names: str) -> None:
        """Raise a clear error when an analysis for ``names`` gets another game's episodes."""
        require(self.game in names,
                f"these episodes are from game {self.game!r}; this analysis needs "
                f"{' or '.join(repr(n) for n in names)}")

    def save(self, path: str | Path) -> None:
        """Write a compressed ``.npz`` (atomically)."""
        header = {"format": EPISODES_FORMAT, "game": self.game, "method": self.method,
                  "game_options": self.game_options, "meta": self.meta,
                  "state_keys": sorted(self.state)}
        arrays = {name: getattr(self, name) for name in ARRAYS}
        arrays.update({f"state_{k}": v for k, v in self.state.items()})
        buf = io.BytesIO()
        np.savez_compressed(buf, header=np.array(json.dumps(header)), **arrays)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> Episodes:
        path = Path(path)
        require(path.is_file(), f"{path}: no such episodes file")
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                arrays = {name: data[name] for name in ARRAYS}
                state = {k: data[f"state_{k}"] for k in header["state_keys"]}
        except (OSError, ValueError, KeyError, json.JSONDecodeError, EOFError) as err:
            raise ProtocolscopeError(f"{path}: not a protocolscope episodes file ({err})") from None
        require(isinstance(header, dict) and header.get("format") == EPISODES_FORMAT,
                f"{path}: not a protocolscope episodes file")
        return cls(game=header["game"], game_options=header["game_options"],
                   method=header["method"], state=state, meta=header["meta"], **arrays)


def _hidden_state(game_name: str, state: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    if game_name == "switch":
        return {"in_room": state["room"].numpy(), "visited": state["visited"].numpy()}
    out = {}
    for key in ("digits", "colours", "image_index", "bits"):
        if key in state:
            out[key] = state[key].numpy()
    return out


def sample_episodes(
    checkpoint: Checkpoint,
    n_episodes: int = 1000,
    seed: int = 0,
    channel: str = "discrete",
    split: str = "test",
) -> Episodes:
    """Roll ``checkpoint``'s policy out greedily and record everything.

    ``channel="discrete"`` is execution (DIAL messages thresholded); ``"training"``
    uses the noisy DRU.  ``split`` picks the MNIST digits (held-out by default).
    """
    check_rollout_request(n_episodes, channel)
    cfg, game, net = checkpoint.config, checkpoint.game, checkpoint.net
    net.eval()
    with torch.inference_mode():
        trace = rollout(net, game, n_episodes, torch.Generator().manual_seed(seed),
                        method=cfg.method, dru=DRU(cfg.sigma, cfg.threshold), epsilon=0.0,
                        noisy_channel=channel == "training", split=split, record=True)
    rec = trace.records

    def episode_major(x: torch.Tensor) -> np.ndarray:
        return x.transpose(0, 1).contiguous().numpy()

    alive = episode_major(trace.alive)
    mask3 = alive[:, :, None]
    return Episodes(
        game=cfg.game,
        game_options=game.config(),
        method=cfg.method,
        actions=episode_major(rec["actions"]) * mask3,
        messages=(episode_major(rec["messages"]) * mask3[..., None]).astype(np.uint8),
        messages_raw=episode_major(rec["messages_raw"]).astype(np.float32) * mask3[..., None],
        received=episode_major(rec["received"]).astype(np.float32) * mask3[..., None],
        q_values=episode_major(rec["q_values"]).astype(np.float32) * mask3[..., None],
        rewards=episode_major(trace.rewards).astype(np.float32),
        alive=alive,
        state=_hidden_state(cfg.game, trace.batch.state),
        meta={"seed": seed, "channel": channel, "split": split,
              "checkpoint": str(checkpoint.path), "epoch": checkpoint.epoch,
              "sigma": cfg.sigma, "version": protocolscope.__version__,
              "oracle_reward": game.oracle_reward()},
    )
