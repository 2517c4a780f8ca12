"""The switch riddle's protocol as a decision tree (Fig. 3c of the paper).

Every day of a switch episode exactly one prisoner, the one in the interrogation room,
decides anything: it says "None" or "Tell" and leaves the bulb On or Off for the next
visitor.  :func:`switch_decisions` turns recorded :class:`~protocolscope.episodes.Episodes`
into one row per such decision: features the deciding agent can observe (the day, the bulb it
sees, its own visits so far) and the decision it took, as one of the classes

* ``"Tell"``: it said Tell (the bulb it leaves does not matter: the episode ends);
* ``"None/On"``, ``"None/Off"``: it said None and left the bulb On / Off;
* ``"None"``: it said None on the last day, when the bulb it leaves is never seen
  (only with ``ignore_unreceived_bulb=True``).

:func:`fit_switch_tree` fits a :class:`sklearn.tree.DecisionTreeClassifier` to them and
measures how faithfully the tree reproduces held-out decisions.  :func:`play_switch_policy`
runs a scripted policy of the same features through the game engine, and
:func:`three_prisoner_protocol` is the optimal n = 3 protocol described in section 6.2.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray
from sklearn.tree import DecisionTreeClassifier, export_text, plot_tree
from torch import Tensor

from protocolscope.analysis.readable import Readable
from protocolscope.episodes import Episodes
from protocolscope.errors import require
from protocolscope.execution.play import make_game, play, record_episodes
from protocolscope.execution.policy import Policy

if TYPE_CHECKING:  # matplotlib is imported lazily: only the plot needs it
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: every feature :func:`switch_decisions` can compute; all are observable by the deciding agent
FEATURES = (
    "day",
    "bulb",
    "visited_before",
    "prior_visits",
    "last_visit_day",
    "bulb_seen_last_visit",
)
#: the features :func:`fit_switch_tree` uses unless told otherwise
DEFAULT_FEATURES = ("day", "bulb", "visited_before", "prior_visits")

TELL, NONE_ON, NONE_OFF, NONE = "Tell", "None/On", "None/Off", "None"

#: a scripted policy: features of the in-room agents (arrays of shape (B,)) -> (tell, bulb)
SwitchPolicy = Callable[[dict[str, NDArray]], tuple[NDArray, NDArray]]


def room_of(episodes: Episodes) -> NDArray[np.int64]:
    """(E, T) index of the agent in the room on each day of switch ``episodes``."""
    episodes.require_game("switch")
    require("in_room" in episodes.state,
            "switch episodes lack the hidden state 'in_room' (who was in the room each day)")
    room = np.asarray(episodes.state["in_room"])
    if room.ndim == 3:  # a one-hot (E, T, n) record
        room = room.argmax(axis=-1)
    require(room.shape == episodes.alive.shape,
            f"state 'in_room' has shape {room.shape}, expected {episodes.alive.shape}")
    return room.astype(np.int64)


def switch_features(room: NDArray, bulb: NDArray, n_agents: int) -> dict[str, NDArray]:
    """Features of the agent in the room, for every (episode, day).

    The feature of day ``t`` depends on ``room[:, :t+1]`` and ``bulb[:, :t+1]`` only, so it can
    be computed while an episode is being played.

    Parameters
    ----------
    room : numpy.ndarray
        (E, T) int: the agent in the room on each day.
    bulb : numpy.ndarray
        (E, T) float: the bulb that agent sees (0 Off, 1 On; 0 on day 1).
    n_agents : int
        Number of prisoners.

    Returns
    -------
    dict of str to numpy.ndarray
        One (E, T) float array per name in :data:`FEATURES`:

        ``day``
            1-based day number;
        ``bulb``
            the bulb the agent sees;
        ``visited_before``
            1 if the agent has been in the room on an earlier day, else 0;
        ``prior_visits``
            how many earlier days it was in the room;
        ``last_visit_day``
            the day of its latest earlier visit (0 if none);
        ``bulb_seen_last_visit``
            the bulb it saw then (-1 if none).
    """
    room = np.asarray(room, dtype=np.int64)
    bulb = np.asarray(bulb, dtype=np.float64)
    e, t = room.shape
    day = np.broadcast_to(np.arange(1, t + 1, dtype=np.float64), (e, t))
    onehot = room[..., None] == np.arange(n_agents)  # (E, T, n)
    prior = np.cumsum(onehot, axis=1) - onehot  # visits strictly before each day
    last_incl = np.maximum.accumulate(np.where(onehot, day[..., None], 0.0), axis=1)
    last_excl = np.concatenate([np.zeros((e, 1, n_agents)), last_incl[:, :-1]], axis=1)

    def at_room(x: NDArray) -> NDArray:
        return np.take_along_axis(x, room[..., None], axis=2)[..., 0].astype(np.float64)

    prior_visits = at_room(prior)
    last_day = at_room(last_excl)
    index = np.maximum(last_day.astype(np.int64) - 1, 0)
    seen = np.where(last_day > 0, np.take_along_axis(bulb, index, axis=1), -1.0)
    return {
        "day": day.copy(),
        "bulb": bulb.copy(),
        "visited_before": (prior_visits > 0).astype(np.float64),
        "prior_visits": prior_visits,
        "last_visit_day": last_day,
        "bulb_seen_last_visit": seen,
    }


def _check_features(features: Sequence[str] | None) -> tuple[str, ...]:
    if features is None:
        return DEFAULT_FEATURES
    names = tuple(features)
    require(len(names) > 0, "features must not be empty")
    for name in names:
        require(name in FEATURES, f"unknown switch feature {name!r}; choose from {FEATURES}")
    require(len(set(names)) == len(names), f"features repeat a name: {names}")
    return names


def switch_decisions(
    episodes: Episodes,
    features: Sequence[str] | None = None,
    ignore_unreceived_bulb: bool = False,
) -> tuple[NDArray[np.float64], NDArray[np.str_], NDArray[np.int64], tuple[str, ...]]:
    """One row per decision of the agent in the room: its features and what it did.

    Parameters
    ----------
    episodes : Episodes
        Switch episodes (``episodes.state["in_room"]`` is needed).
    features : sequence of str, optional
        Names from :data:`FEATURES`; :data:`DEFAULT_FEATURES` by default.
    ignore_unreceived_bulb : bool, default False
        Label "None" on the last day as ``"None"``: that bulb is never seen by anyone, so
        the policy's choice there may be arbitrary.  By default it is ``"None/On"`` or
        ``"None/Off"`` like any other day.

    Returns
    -------
    x : numpy.ndarray
        (D, F) features of the ``D`` decisions (alive days), columns in ``names`` order.
    y : numpy.ndarray
        (D,) class labels: ``"Tell"``, ``"None/On"``, ``"None/Off"`` or ``"None"``.
    episode : numpy.ndarray
        (D,) the episode each decision belongs to.
    names : tuple of str
        The feature names.
    """
    names = _check_features(features)
    room = room_of(episodes)
    require(episodes.messages.shape[-1] >= 1, "switch episodes have no message bits")
    idx = room[..., None]
    action = np.take_along_axis(episodes.actions, idx, axis=2)[..., 0]
    left = np.take_along_axis(episodes.messages[..., 0], idx, axis=2)[..., 0] > 0
    seen = np.take_along_axis(episodes.received[..., 0], idx, axis=2)[..., 0]
    feats = switch_features(room, seen, episodes.n_agents)
    alive = np.asarray(episodes.alive, dtype=bool)
    labels = np.where(action == 1, TELL, np.where(left, NONE_ON, NONE_OFF)).astype("<U8")
    if ignore_unreceived_bulb:
        last = np.zeros_like(alive)
        last[:, -1] = True
        labels = np.where(last & (action != 1), NONE, labels)
    x = np.stack([feats[name][alive] for name in names], axis=1)
    episode = np.broadcast_to(np.arange(episodes.n_episodes)[:, None], alive.shape)[alive]
    return x, labels[alive], episode.astype(np.int64), names


@dataclass(frozen=True)
class SwitchTree(Readable):
    """A decision tree read off a switch policy (the result of :func:`fit_switch_tree`).

    Attributes
    ----------
    tree : sklearn.tree.DecisionTreeClassifier
        Fitted on the training episodes' decisions.
    feature_names : tuple of str
        The features, in the tree's column order.
    class_names : tuple of str
        The decision classes, in the tree's order (``tree.classes_``).
    fidelity : float
        Fraction of held-out decisions the tree reproduces (of the training decisions when
        ``test_fraction == 0``).
    train_fidelity : float
        The same on the training decisions.
    n_decisions : int
        All decisions (alive days) in the episodes.
    n_held_out : int
        Decisions in the held-out episodes.
    class_counts : dict of str to int
        How often each class occurs among all decisions.
    text : str
        ``sklearn.tree.export_text`` of the tree.
    """

    tree: DecisionTreeClassifier
    feature_names: tuple[str, ...]
    class_names: tuple[str, ...]
    fidelity: float
    train_fidelity: float
    n_decisions: int
    n_held_out: int
    class_counts: dict[str, int]
    text: str

    def plot(self, ax: Axes | None = None, fontsize: int = 8) -> Figure:
        """Draw the tree with :func:`sklearn.tree.plot_tree`.

        Parameters
        ----------
        ax : matplotlib.axes.Axes, optional
            Where to draw; by default on a new pyplot-free ``Figure``.
        fontsize : int, default 8
            Font size of the node boxes.

        Returns
        -------
        matplotlib.figure.Figure
            The figure holding ``ax``.
        """
        if ax is None:
            from matplotlib.figure import Figure

            depth = max(self.tree.get_depth(), 1)
            fig = Figure(figsize=(max(6.0, 2.2 * self.tree.get_n_leaves()), 1.6 * depth + 1.5),
                         layout="constrained")
            ax = fig.add_subplot()
        if not hasattr(ax.figure.canvas, "get_renderer"):  # plot_tree measures its text
            from matplotlib.backends.backend_agg import FigureCanvasAgg

            FigureCanvasAgg(ax.figure)
        plot_tree(self.tree, ax=ax, feature_names=list(self.feature_names),
                  class_names=list(self.class_names), filled=True, impurity=False,
                  rounded=True, fontsize=fontsize)
        ax.set_title(f"switch protocol: fidelity {self.fidelity:.3f} "
                     f"on {self.n_held_out or self.n_decisions} decisions")
        return ax.figure


def fit_switch_tree(
    episodes: Episodes,
    max_depth: int | None = None,
    test_fraction: float = 0.3,
    seed: int = 0,
    features: Sequence[str] | None = None,
    ignore_unreceived_bulb: bool = False,
) -> SwitchTree:
    """Fit a decision tree to the decisions of the agent in the room (Fig. 3c).

    The episodes are split, at random with ``seed``, into training and held-out episodes
    (never one episode's days on both sides); the tree is fitted to the training decisions
    and ``fidelity`` is the fraction of held-out decisions it reproduces.

    Parameters
    ----------
    episodes : Episodes
        Switch episodes, e.g. from :func:`protocolscope.execution.play.sample_episodes`.
    max_depth : int, optional
        Depth limit of the tree; unlimited by default (a deterministic policy of the
        features is then fitted exactly).
    test_fraction : float, default 0.3
        Fraction of episodes held out, ``0 <= test_fraction < 1``.
    seed : int, default 0
        Seed of the split and of the tree's tie-breaking.
    features : sequence of str, optional
        Features to use (see :func:`switch_decisions`); :data:`DEFAULT_FEATURES` by default.
    ignore_unreceived_bulb : bool, default False
        See :func:`switch_decisions`; set it when the tree grows branches for the last day
        only to follow bulbs nobody sees.

    Returns
    -------
    SwitchTree
        The tree, its text, its fidelity and the class counts.

    Raises
    ------
    ProtocolscopeError
        For episodes of another game, or too few episodes to split.
    """
    require(isinstance(test_fraction, (int, float)) and 0.0 <= test_fraction < 1.0,
            f"test_fraction must be in [0, 1), got {test_fraction!r}")
    require(max_depth is None or (isinstance(max_depth, int) and max_depth >= 1),
            f"max_depth must be a positive integer or None, got {max_depth!r}")
    x, y, episode, names = switch_decisions(episodes, features, ignore_unreceived_bulb)
    require(len(y) > 0, "these switch episodes contain no decisions (no alive day)")
    n_test = int(round(test_fraction * episodes.n_episodes))
    require(n_test < episodes.n_episodes,
            f"test_fraction={test_fraction} leaves no training episodes "
            f"out of {episodes.n_episodes}")
    order = np.random.default_rng(seed).permutation(episodes.n_episodes)
    held = np.zeros(episodes.n_episodes, dtype=bool)
    held[order[:n_test]] = True
    test = held[episode]
    tree = DecisionTreeClassifier(max_depth=max_depth, random_state=seed)
    tree.fit(x[~test], y[~test])
    train_fidelity = float(np.mean(tree.predict(x[~test]) == y[~test]))
    fidelity = float(np.mean(tree.predict(x[test]) == y[test])) if test.any() else train_fidelity
    classes, counts = np.unique(y, return_counts=True)
    return SwitchTree(
        tree=tree,
        feature_names=names,
        class_names=tuple(str(c) for c in tree.classes_),
        fidelity=fidelity,
        train_fidelity=train_fidelity,
        n_decisions=int(len(y)),
        n_held_out=int(test.sum()),
        class_counts={str(c): int(k) for c, k in zip(classes, counts, strict=True)},
        text=export_text(tree, feature_names=list(names)),
    )


# ---------------------------------------------------------------------------------------------
# scripted policies
# ---------------------------------------------------------------------------------------------


def three_prisoner_protocol(features: dict[str, NDArray]) -> tuple[NDArray, NDArray]:
    """The optimal n = 3 protocol of section 6.2, as a :data:`SwitchPolicy`.

    The bulb counts the prisoners who have been in the room: Off means one, On means two.
    Day 1: leave it Off (one prisoner has visited).  Later, a prisoner who has been in the
    room before leaves the bulb as it is; one who has not either says Tell (the bulb is On:
    two others have visited) or turns the bulb On (it was Off: he is the second).

    Parameters
    ----------
    features : dict of str to numpy.ndarray
        ``day``, ``bulb`` and ``visited_before`` of the agents in the room.

    Returns
    -------
    tell, bulb : numpy.ndarray
        Whether each agent says Tell, and the bulb (0/1) it leaves.
    """
    day, bulb = features["day"], features["bulb"] > 0.5
    new = features["visited_before"] < 0.5
    later = day >= 2
    tell = later & new & bulb
    leave = later & (bulb | new)
    return tell, leave.astype(np.float64)


def play_switch_policy(
    policy: SwitchPolicy,
    n_agents: int = 3,
    n_episodes: int = 1000,
    seed: int = 0,
    n_steps: int | None = None,
) -> Episodes:
    """Play a scripted policy of the agent in the room through the switch game engine.

    Parameters
    ----------
    policy : callable
        ``policy(features) -> (tell, bulb)``: ``features`` maps each name of :data:`FEATURES`
        to a (B,) array for the agents in the room on the current day (see
        :func:`switch_features`); ``tell`` is a (B,) bool array, ``bulb`` the (B,) 0/1 bulb
        each leaves.
    n_agents : int, default 3
        Number of prisoners.
    n_episodes : int, default 1000
        Episodes to play.
    seed : int, default 0
        Seed of the game (who is in the room when).
    n_steps : int, optional
        Days per episode; the game's default ``4 n - 6`` by default.

    Returns
    -------
    Episodes
        With ``method="scripted"``, ``messages_raw`` equal to the bits and zero ``q_values``;
        the mean reward is ``episodes.episode_reward.mean()``.
    """
    require(isinstance(n_episodes, int) and n_episodes > 0,
            f"episodes must be a positive integer, got {n_episodes!r}")
    options = {"n_agents": n_agents} if n_steps is None else {"n_agents": n_agents,
                                                              "n_steps": n_steps}
    game = make_game("switch", **options)
    player = Policy(_ScriptedSwitch(policy, game.n_agents), game, method="dial",
                    name=getattr(policy, "__name__", repr(policy)))
    trace = play(player, n_episodes, seed, record=True)
    played = record_episodes(player, trace, "switch", {"seed": seed, "policy": player.name})
    # a scripted policy has no scores: its bits are its raw messages and its Q-values zero
    played.messages_raw = played.messages.astype(np.float32)
    played.q_values = np.zeros_like(played.q_values)
    return played


class _ScriptedSwitch:
    """A switch policy of the agent in the room as an actor of the policy contract
    (:mod:`protocolscope.execution.policy`): its memory is the days so far (who was in the room, the
    bulb they saw), from which :func:`switch_features` gives today's features; it scores
    Tell 1 when the policy tells (the legal action of highest score is played: Tell only
    in the room) and sends the bulb as a DIAL word (+1 on, -1 off)."""

    def __init__(self, policy: SwitchPolicy, n_agents: int) -> None:
        self.policy, self.n_agents = policy, n_agents

    def initial_state(self, batch_size: int) -> tuple:
        return ()

    def task_gates(self, obs: Tensor) -> None:
        return None

    def __call__(self, obs: Tensor, heard: Tensor, prev_action: Tensor, state: Any,
                 prev_message: Tensor | None, task: Any, step: int = 0) -> tuple:
        b, n = obs.shape
        rows = torch.arange(b)
        room_today = obs.argmax(dim=1)
        history = list(state or ()) + [(room_today.numpy(), heard[rows, room_today, 0].numpy())]
        room = np.stack([r for r, _ in history], axis=1)
        seen = np.stack([s for _, s in history], axis=1)
        feats = {k: v[:, -1] for k, v in switch_features(room, seen, n).items()}
        tell, bulb = self.policy(feats)
        tell = torch.as_tensor(np.asarray(tell, dtype=bool).reshape(b))
        bulb = torch.as_tensor(np.asarray(bulb, dtype=np.float32).reshape(b)) > 0.5
        scores = torch.zeros(b, n, 2)
        scores[rows, room_today, 1] = tell.float()
        words = torch.full((b, n, 1), -1.0)
        words[rows, room_today, 0] = torch.where(bulb, 1.0, -1.0)
        return scores, words, tuple(history)


def switch_protocol_view(episodes: Episodes) -> tuple[list[str], dict, dict]:
    """The switch riddle's view in ``protocolscope analyze``: the decision tree, as
    (text lines, metrics, figures)."""
    tree = fit_switch_tree(episodes)
    lines = [f"Decision tree of the agent in the room (fidelity {tree.fidelity:.3f} "
             f"on {tree.n_held_out} held-out decisions):", "", tree.text]
    metrics = {"tree": {"fidelity": tree.fidelity, "n_decisions": tree.n_decisions,
                        "depth": int(tree.tree.get_depth()),
                        "leaves": int(tree.tree.get_n_leaves())}}
    return lines, metrics, {"tree.png": tree.plot()}


#: the paper-specific protocol views of this module, by game (``protocolscope analyze``)
PROTOCOL_VIEWS = {"switch": switch_protocol_view}
