"""Recorded episodes: the one record every protocol analysis reads.

The record is data only: numpy arrays over (episode E, step T, agent n) and plain JSON
values, and this module imports nothing of the trainer or the games.
:func:`protocolscope.execution.play.sample_episodes` plays a checkpoint's policy greedily and
returns one.
Steps after an episode ended hold zeros and ``alive`` is False there.
:meth:`Episodes.from_arrays` (and :meth:`Episodes.speaker_listener`) build the same
record from the arrays of any other trainer; :meth:`Episodes.save` writes the
versioned ``.npz`` schema that docs/analysis.md documents, and :meth:`Episodes.load`
also reads a plain ``.npz`` of arrays with those names and no header.

``messages_raw`` is what the network emitted before the channel: for DIAL the
real-valued message output ``m`` (the DRU's input); for RIAL the message it chose,
as bits (RIAL has no real-valued message); for NoComm zeros.

``received_from[e, t, a]`` is the agent whose message of step ``t - 1`` agent ``a``
receives at step ``t`` (-1: nothing); a message sent at step ``t`` is received at step
``t + 1``.  ``features[name]`` is an (E, T, n) or (E, T, n, k) array: what agent ``a``
knows or is at step ``t`` (its digit, its colour, whether it is in the room), the
candidate meanings of its messages.  Both come from the game's own description
(:class:`~protocolscope.games.base.Game`: ``heard``, recorded by the rollout, and
``features``; ``meta`` keeps its ``feature_specs`` and ``state_specs``), so no code here
names a game.  A record that does not hold them (a schema-1 file, a hand-built record
naming a registered game) gets them from the describers registered with
:func:`register_describer` (:mod:`protocolscope.games.describe` registers the game
registry's), each asked once when the record is made.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from protocolscope.errors import ProtocolscopeError, require
from protocolscope.runs.storage import atomic_write_bytes

ARRAYS = ("actions", "messages", "messages_raw", "received", "q_values", "rewards", "alive")
EPISODES_FORMAT = "protocolscope-episodes"
#: the ``.npz`` schema version that :meth:`Episodes.save` writes (1: no routing, no features)
EPISODES_FORMAT_VERSION = 2
#: arrays :meth:`Episodes.from_arrays` can fill in when a record does not give them
OPTIONAL_ARRAYS = ("actions", "rewards", "alive", "messages_raw", "received", "q_values",
                   "received_from")

#: what a describer gives for a record that lacks its own description: any of
#: ``"features"``, ``"received_from"`` and ``"meta"`` (``feature_specs``,
#: ``hidden_features``), or nothing when it does not know the record's game
Describer = Callable[["Episodes"], Mapping[str, Any]]
_DESCRIBERS: list[Describer] = []


def register_describer(describer: Describer) -> None:
    """Ask ``describer`` for what a record made without ``features``, ``received_from``
    or the game's feature specs lacks (the game registry registers one: a record of a
    registered game is described by that game)."""
    if describer not in _DESCRIBERS:
        _DESCRIBERS.append(describer)


@dataclass
class Episodes:
    """Recorded episodes (see the module docstring for each array).

    Greedy episodes of a checkpoint (:func:`protocolscope.execution.play.sample_episodes`), a
    scripted policy's, or any other trainer's (:meth:`from_arrays`).  ``features`` and
    ``received_from`` left empty are derived from the hidden state by the registered game
    the record names, once, when it is made (:mod:`protocolscope.games.describe`); a record
    of another game that gives no ``received_from`` has none, and the analyses that need to
    know who heard what
    (listening, used messages) say so.
    """

    game: str
    game_options: dict[str, Any]
    method: str
    actions: np.ndarray  # (E, T, n) int64
    messages: np.ndarray  # (E, T, n, L) integer symbols as sent (bits: 0/1, uint8)
    messages_raw: np.ndarray  # (E, T, n, L) float32, before the channel
    received: np.ndarray  # (E, T, n, L) float32, what each agent received
    q_values: np.ndarray  # (E, T, n, |U|) float32 (|U| may be 0: none recorded)
    rewards: np.ndarray  # (E, T) float32
    alive: np.ndarray  # (E, T) bool: the step happened
    state: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    features: dict[str, np.ndarray] = field(default_factory=dict)  # (E, T, n[, k])
    received_from: np.ndarray | None = None  # (E, T, n) int64, -1: nothing received

    def __post_init__(self) -> None:
        if self.features and self.received_from is not None and "feature_specs" in self.meta:
            return
        for describer in _DESCRIBERS:
            found = describer(self)
            if not found:
                continue
            if not self.features and found.get("features"):
                self.features = dict(found["features"])
            if self.received_from is None and found.get("received_from") is not None:
                self.received_from = found["received_from"]
            self._described = dict(found.get("meta", {}))
            return

    def _description(self, key: str) -> Any:
        """``meta[key]``, else what a describer said about the record's game (None)."""
        if key in self.meta:
            return self.meta[key]
        return getattr(self, "_described", {}).get(key)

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
    def message_length(self) -> int:
        """Symbols per message (bits, for the built-in games)."""
        return int(self.messages.shape[3])

    @property
    def vocab_size(self) -> int:
        """Distinct symbols a message position can take: ``meta["vocab_size"]``, or for a
        record that does not say, ``max(2, largest symbol + 1)``."""
        if "vocab_size" in self.meta:
            return int(self.meta["vocab_size"])
        top = int(self.messages.max()) if self.messages.size else 0
        return max(2, top + 1)

    @property
    def observed_features(self) -> tuple[str, ...]:
        """The features an agent itself observes: all but the hidden ones
        (``meta["hidden_features"]``, else those the registered game marks
        ``observed=False``: for the switch riddle ``n_visited``)."""
        hidden = self._description("hidden_features") or []
        return tuple(sorted(k for k in self.features if k not in set(hidden)))

    @property
    def meaning(self) -> str | None:
        """The feature a protocol of this game should carry: the first of the game's
        ``feature_specs`` that the record holds (``meta["feature_specs"]``, else the
        registered game's); else the first feature by name; None without features."""
        names = [s["name"] for s in self._description("feature_specs") or ()]
        names = [n for n in names if n in self.features] or sorted(self.features)
        return names[0] if names else None

    @property
    def missing(self) -> tuple[str, ...]:
        """The arrays :meth:`from_arrays` was not given and filled with placeholders."""
        return tuple(self.meta.get("missing", ()))

    @property
    def episode_reward(self) -> np.ndarray:
        return self.rewards.sum(axis=1)

    def require_game(self, *names: str) -> None:
        """Raise a clear error when an analysis for ``names`` gets another game's episodes."""
        require(self.game in names,
                f"these episodes are from game {self.game!r}; this analysis needs "
                f"{' or '.join(repr(n) for n in names)}")

    def require_arrays(self, *names: str) -> None:
        """Raise a clear error when an analysis needs arrays the record did not give."""
        absent = [n for n in names if (n == "received_from" and self.received_from is None)
                  or (n != "received_from" and n in self.missing)]
        require(not absent, f"this record has no {', '.join(absent)} (it was not given to "
                            "Episodes.from_arrays); this analysis needs it")

    def heard_messages(self) -> np.ndarray:
        """(E, T, n) bool: agent ``a``'s message of step ``t`` is heard, that is received at
        step ``t + 1`` by some agent (needs ``received_from``)."""
        self.require_arrays("received_from")
        routing = np.asarray(self.received_from)
        e, t, n = self.actions.shape
        used = np.zeros((e, t, n), dtype=bool)
        rows, steps, agents = np.nonzero((routing[:, 1:] >= 0) & self.alive[:, 1:, None])
        used[rows, steps, routing[rows, steps + 1, agents]] = True
        return used


    def save(self, path: str | Path) -> None:
        """Write a compressed ``.npz`` (atomically), schema version 2 (docs/analysis.md)."""
        header = {"format": EPISODES_FORMAT, "format_version": EPISODES_FORMAT_VERSION,
                  "game": self.game, "method": self.method,
                  "game_options": self.game_options, "meta": self.meta,
                  "state_keys": sorted(self.state), "feature_keys": sorted(self.features)}
        arrays = {name: getattr(self, name) for name in ARRAYS}
        if self.received_from is not None:
            arrays["received_from"] = np.asarray(self.received_from)
        arrays.update({f"state_{k}": v for k, v in self.state.items()})
        arrays.update({f"feature_{k}": v for k, v in self.features.items()})
        buf = io.BytesIO()
        np.savez_compressed(buf, header=np.array(json.dumps(header)), **arrays)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> Episodes:
        """Read a file :meth:`save` wrote (schema 1 or 2), or a plain ``.npz`` of arrays.

        A file without a ``header`` is read as :meth:`from_arrays` would read its arrays:
        ``messages`` (required), ``actions``, ``rewards``, ``alive``, ``received_from``,
        ``messages_raw``, ``received``, ``q_values``, ``feature_<name>`` and
        ``state_<name>``; its game is ``"external"``.
        """
        path = Path(path)
        require(path.is_file(), f"{path}: no such episodes file")
        try:
            with np.load(path, allow_pickle=False) as data:
                names = set(data.files)
                if "header" not in names:
                    arrays = {k: data[k] for k in names}
                    header = None
                else:
                    header = json.loads(str(data["header"]))
                    arrays = {name: data[name] for name in ARRAYS}
                    state = {k: data[f"state_{k}"] for k in header["state_keys"]}
                    features = {k: data[f"feature_{k}"] for k in header.get("feature_keys", ())}
                    routing = data["received_from"] if "received_from" in names else None
        except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError,
                EOFError, zipfile.BadZipFile) as err:  # a torn or foreign zip: BadZipFile
            raise ProtocolscopeError(f"{path}: not a protocolscope episodes file ({err})") from None
        if header is None:
            require("messages" in arrays,
                    f"{path}: not a protocolscope episodes file (no header and no 'messages' "
                    "array; docs/analysis.md gives the schema)")
            return _from_plain_arrays(arrays, path)
        require(isinstance(header, dict) and header.get("format") == EPISODES_FORMAT,
                f"{path}: not a protocolscope episodes file")
        version = header.get("format_version", 1)
        require(version in (1, 2), f"{path}: episodes schema version {version!r} is not "
                                   f"supported (this protocolscope reads 1 and 2)")
        return cls(game=header["game"], game_options=header["game_options"],
                   method=header["method"], state=state, meta=header["meta"],
                   features=features, received_from=routing, **arrays)

    @classmethod
    def from_arrays(
        cls,
        messages: ArrayLike,
        actions: ArrayLike | None = None,
        rewards: ArrayLike | None = None,
        alive: ArrayLike | None = None,
        received_from: ArrayLike | None = None,
        features: Mapping[str, ArrayLike] | None = None,
        state: Mapping[str, ArrayLike] | None = None,
        messages_raw: ArrayLike | None = None,
        received: ArrayLike | None = None,
        q_values: ArrayLike | None = None,
        *,
        game: str = "external",
        method: str = "external",
        game_options: Mapping[str, Any] | None = None,
        meta: Mapping[str, Any] | None = None,
        vocab_size: int | None = None,
        threshold: float = 0.0,
    ) -> Episodes:
        """Build a record from the arrays of any trainer (EGG, JaxMARL, your own code).

        Shapes are over (episode E, step T, agent n, message position L).  Only
        ``messages`` is required; every array left out is filled in (see below) and
        listed in ``meta["missing"]``, and an analysis that needs it says so.

        Parameters
        ----------
        messages : array_like
            (E, T, n, L) or (E, T, n) (one symbol per message) messages as sent.  Integer
            (or boolean) values are symbols ``0 .. V-1``; real values are a continuous
            channel: they become ``messages_raw`` and the symbols are ``raw > threshold``.
        actions : array_like, optional
            (E, T, n) integer environment actions (default zeros, marked missing).
        rewards : array_like, optional
            (E, T) team reward, or (E,) one reward per episode, put on its last alive
            step (default zeros, marked missing).
        alive : array_like, optional
            (E, T) bool: the step happened (default: every step).
        received_from : array_like, optional
            (E, T, n) integer: the agent whose message of step ``t - 1`` agent ``a``
            receives at step ``t``, -1 for nothing (at ``t = 0`` always -1).  A one-shot
            speaker -> listener game is T = 2: the speaker talks at step 0, the listener
            hears it and acts at step 1 (:meth:`speaker_listener`).  Default: unknown.
        features : mapping of str to array_like, optional
            Per-agent observations or features: (E, T, n) or (E, T, n, k) arrays, any
            values (each distinct value, or row for ``k > 1``, is one symbol).  (E, n)
            arrays (constant over the episode) are broadcast over the steps.
        state : mapping of str to array_like, optional
            The hidden state: any arrays with a leading E axis, kept as they are.
        messages_raw, received, q_values : array_like, optional
            (E, T, n, L) pre-channel messages (default: the symbols as floats), (E, T, n,
            L) what each agent received (default: from ``received_from``, else zeros) and
            (E, T, n, U) action values (default: none, U = 0).
        game, method : str
            Names of the game and the learner (``"external"``).  Naming a registered game
            (``protocolscope games``) derives ``features`` and ``received_from`` from
            ``state`` where they are not given (:mod:`protocolscope.games.describe`) and
            asks for its game-specific analyses too.
        game_options, meta : mapping, optional
            Kept in the record (and in the ``.npz`` header).  ``meta["hidden_features"]``
            names the features no agent observes (:attr:`observed_features`).
        vocab_size : int, optional
            Symbols per position, when the record does not use them all.
        threshold : float, default 0.0
            Discretisation threshold of real-valued messages.

        Returns
        -------
        Episodes
            The record; ``meta["missing"]`` lists what was filled in.

        Raises
        ------
        ProtocolscopeError
            For an array of the wrong shape or type, a sender index out of range, or a
            feature that does not match the episodes.
        """
        missing: list[str] = []
        msg = np.asarray(messages)
        require(msg.ndim in (3, 4), f"messages must be (E, T, n) or (E, T, n, L), "
                                    f"got shape {msg.shape}")
        if msg.ndim == 3:
            msg = msg[..., None]
        e, t, n, length = msg.shape
        require(e > 0 and t > 0 and n > 0 and length > 0,
                f"messages must have no empty axis, got shape {msg.shape}")
        require(msg.dtype.kind in "biuf", f"messages must be numbers, got dtype {msg.dtype}")
        require(bool(np.all(np.isfinite(msg))) if msg.dtype.kind == "f" else True,
                "messages must be finite")
        if msg.dtype.kind == "f" and not bool(np.all(msg == np.round(msg))):
            raw = msg.astype(np.float32) if messages_raw is None else messages_raw
            msg = (msg > threshold).astype(np.int64)
            messages_raw = raw
        symbols = msg.astype(np.int64)
        require(bool(np.all(symbols >= 0)), "message symbols must be >= 0")
        top = int(symbols.max())
        symbols = symbols.astype(np.uint8 if top < 256 else np.int64)

        def shaped(value: ArrayLike | None, name: str, shape: tuple[int, ...], dtype: Any,
                   default: Any = 0) -> np.ndarray:
            if value is None:
                if name in ("actions", "rewards"):
                    missing.append(name)
                return np.full(shape, default, dtype=dtype)
            arr = np.asarray(value)
            require(arr.shape == shape, f"{name} must have shape {shape}, got {arr.shape}")
            if np.dtype(dtype).kind in "iu":
                require(arr.dtype.kind in "biu" or bool(np.all(arr == np.round(arr))),
                        f"{name} must be integers")
            return arr.astype(dtype)

        alive_arr = shaped(alive, "alive", (e, t), bool, True)
        act = shaped(actions, "actions", (e, t, n), np.int64)
        require(bool(np.all(act >= 0)), "actions must be >= 0")
        if rewards is not None and np.asarray(rewards).shape == (e,):
            per_episode = np.asarray(rewards, dtype=np.float32)
            rew = np.zeros((e, t), dtype=np.float32)
            last = np.where(alive_arr.any(axis=1), t - 1 - np.argmax(alive_arr[:, ::-1], axis=1), 0)
            rew[np.arange(e), last] = per_episode
        else:
            rew = shaped(rewards, "rewards", (e, t), np.float32)
        routing = None
        if received_from is not None:
            routing = shaped(received_from, "received_from", (e, t, n), np.int64)
            require(bool(np.all((routing >= -1) & (routing < n))),
                    f"received_from must be -1 or an agent index 0..{n - 1}")
            require(bool(np.all(routing[:, 0] == -1)),
                    "received_from must be -1 at step 0 (a message is heard one step later)")
            routing = np.where(alive_arr[:, :, None], routing, -1)
        mask4 = alive_arr[:, :, None, None]
        raw = (symbols.astype(np.float32) if messages_raw is None
               else shaped(messages_raw, "messages_raw", (e, t, n, length), np.float32))
        if received is not None:
            heard = shaped(received, "received", (e, t, n, length), np.float32)
        elif routing is not None:
            heard = np.zeros((e, t, n, length), dtype=np.float32)
            rows, steps, agents = np.nonzero(routing >= 0)
            heard[rows, steps, agents] = symbols[rows, steps - 1, routing[rows, steps, agents]]
        else:
            heard = np.zeros((e, t, n, length), dtype=np.float32)
        if q_values is None:
            q = np.zeros((e, t, n, 0), dtype=np.float32)
        else:
            q = np.asarray(q_values, dtype=np.float32)
            require(q.ndim == 4 and q.shape[:3] == (e, t, n),
                    f"q_values must have shape ({e}, {t}, {n}, U), got {q.shape}")
        feats = {str(k): _feature_array(k, v, e, t, n) for k, v in (features or {}).items()}
        hidden = {}
        for key, value in (state or {}).items():
            arr = np.asarray(value)
            require(arr.ndim >= 1 and arr.shape[0] == e,
                    f"state {key!r} must have a leading axis of {e} episodes, got {arr.shape}")
            require(arr.dtype.kind in "biuf", f"state {key!r} must be numbers")
            hidden[str(key)] = arr
        info = dict(meta or {})
        info["missing"] = missing
        if vocab_size is not None:
            require(isinstance(vocab_size, (int, np.integer)) and vocab_size > top,
                    f"vocab_size must be an integer above the largest symbol {top}, "
                    f"got {vocab_size!r}")
            info["vocab_size"] = int(vocab_size)
        return cls(game=str(game), game_options=dict(game_options or {}), method=str(method),
                   actions=act * alive_arr[:, :, None], messages=symbols * mask4,
                   messages_raw=raw * mask4, received=heard * mask4, q_values=q, rewards=rew,
                   alive=alive_arr, state=hidden, meta=info, features=feats,
                   received_from=routing if routing is not None else None)

    @classmethod
    def speaker_listener(
        cls,
        messages: ArrayLike,
        listener_actions: ArrayLike | None = None,
        features: Mapping[str, ArrayLike] | None = None,
        rewards: ArrayLike | None = None,
        **kwargs: Any,
    ) -> Episodes:
        """A one-shot speaker -> listener game (a Lewis game, EGG's sender/receiver).

        Agent 0 (the speaker) sees ``features`` and sends ``messages`` at step 0; agent 1
        (the listener) receives them at step 1 and takes ``listener_actions``.  The record
        has T = 2, n = 2; the speaker's action is 0, the listener's step-0 message is the
        symbol 0 (nobody hears it), and the listener's features are -1: it does not see
        them (use :meth:`from_arrays` for a listener that sees something).

        Parameters
        ----------
        messages : array_like
            (E, L) or (E,) symbols (or real values, see :meth:`from_arrays`).
        listener_actions : array_like, optional
            (E,) the listener's choice.
        features : mapping of str to array_like, optional
            (E,) or (E, k) what the speaker sees (the meaning of its message).
        rewards : array_like, optional
            (E,) the reward of each episode.
        **kwargs
            Passed on to :meth:`from_arrays` (``game``, ``meta``, ``vocab_size`` ...).

        Returns
        -------
        Episodes
        """
        msg = np.asarray(messages)
        require(msg.ndim in (1, 2) and msg.shape[0] > 0,
                f"speaker messages must be (E,) or (E, L), got shape {msg.shape}")
        msg = msg.reshape(msg.shape[0], -1)
        e, length = msg.shape
        full = np.zeros((e, 2, 2, length), dtype=msg.dtype)
        full[:, 0, 0] = msg
        actions = None
        if listener_actions is not None:
            act = np.asarray(listener_actions)
            require(act.shape == (e,), f"listener_actions must have shape ({e},), got {act.shape}")
            actions = np.zeros((e, 2, 2), dtype=np.int64)
            actions[:, 1, 1] = act
        routing = np.full((e, 2, 2), -1, dtype=np.int64)
        routing[:, 1, 1] = 0
        feats = {}
        for key, value in (features or {}).items():
            arr = np.asarray(value)
            require(arr.ndim in (1, 2) and arr.shape[0] == e,
                    f"feature {key!r} must be (E,) or (E, k) with E = {e}, got {arr.shape}")
            seen = np.full((e, 2, 2, arr.reshape(e, -1).shape[1]), -1, dtype=np.float64
                           if arr.dtype.kind == "f" else np.int64)
            seen[:, :, 0] = arr.reshape(e, 1, -1)
            feats[key] = seen[..., 0] if arr.ndim == 1 else seen
        return cls.from_arrays(full, actions=actions, rewards=rewards, received_from=routing,
                               features=feats, **kwargs)


def _feature_array(name: str, value: ArrayLike, e: int, t: int, n: int) -> np.ndarray:
    arr = np.asarray(value)
    require(arr.dtype.kind in "biuf", f"feature {name!r} must be numbers, got {arr.dtype}")
    if arr.shape == (e, n):
        arr = np.broadcast_to(arr[:, None, :], (e, t, n))
    require(arr.ndim in (3, 4) and arr.shape[:3] == (e, t, n),
            f"feature {name!r} must have shape ({e}, {t}, {n}) or ({e}, {t}, {n}, k) "
            f"(or ({e}, {n}), constant over steps), got {arr.shape}")
    return np.ascontiguousarray(arr)


def _from_plain_arrays(arrays: dict[str, np.ndarray], path: Path) -> Episodes:
    """An :class:`Episodes` from a header-less ``.npz`` (the names of :meth:`from_arrays`)."""
    known = {"messages", *OPTIONAL_ARRAYS}
    features = {k[len("feature_"):]: v for k, v in arrays.items() if k.startswith("feature_")}
    state = {k[len("state_"):]: v for k, v in arrays.items() if k.startswith("state_")}
    other = sorted(k for k in arrays if k not in known and not k.startswith(("feature_", "state_")))
    require(not other, f"{path}: unknown arrays {', '.join(other)} (expected messages, "
                       f"{', '.join(OPTIONAL_ARRAYS)}, feature_<name>, state_<name>)")
    given = {k: arrays[k] for k in known if k in arrays}
    try:
        return Episodes.from_arrays(features=features, state=state,
                                    meta={"source": str(path)}, **given)
    except ProtocolscopeError as err:
        raise ProtocolscopeError(f"{path}: {err}") from None

