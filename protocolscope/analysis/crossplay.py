"""Cross-play: can the agents of two runs play together? (docs/analysis.md, "Cross-play").

For every ordered pair (i, j) of runs, the senders of run i play with the receivers of run
j, greedily, on the same held-out episodes as an evaluation.  Who sends and who receives
comes from the game's own routing (:meth:`Game.heard` over one batch):

* a game with roles (some agents only send, the others only receive: Lewis, MPE
  speaker-listener) pairs by role: the senders are run i's, the receivers run j's;
* a game whose agents all send and receive (the switch riddle, the MNIST games) puts one
  agent k of each episode on run i's network and the others on run j's, and averages
  over k: two networks in one episode.  A network without shared parameters plays its
  agent k with its own group k (an -NS run plays agent against agent).

Entry (i, i) is self-play: the run's evaluation on the same episodes.  Beside the raw
matrix, the same matrix after the best relabelling of run i's words for run j's
receivers: a permutation of the ``2**bits`` words found from the two runs' code tables
(the words each run's senders send on the same episodes, matched by the Hungarian
algorithm), applied to what run j's receivers hear of run i's senders.  "The same
protocol, relabelled" is low raw and high relabelled; "a different protocol" is low in
both.  Runs are compatible when their relabelled cross-play reaches ``compatible`` of
each one's self-play both ways; the clusters are the connected groups of compatible runs.

Both networks play every row and each keeps its own memory; a row's outputs come from
the network that plays its agent.  That is exact for networks whose rows do not interact
(batch norm on running statistics, the default); with ``bn_eval="batch"`` the batch
statistics mix the rows each network computes but does not play.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from protocolscope.analysis.readable import Readable, text_table
from protocolscope.errors import require
from protocolscope.execution.play import play
from protocolscope.execution.policy import Policy, as_policy


@dataclass(frozen=True)
class CrossPlay(Readable):
    """The cross-play of ``names``: ``raw[i, j]`` and ``relabelled[i, j]`` are the
    normalised rewards of run i's senders with run j's receivers (the diagonal: self-play);
    ``permutations[i][j]`` the word map applied to i's words for j's receivers."""

    names: tuple[str, ...]
    raw: np.ndarray
    relabelled: np.ndarray
    permutations: tuple[tuple[tuple[int, ...], ...], ...]
    pairing: str  # "roles" or "one agent"
    senders: tuple[int, ...]
    episodes: int
    seed: int
    compatible: float

    @property
    def self_play(self) -> np.ndarray:
        return np.diag(self.raw).copy()

    def summary(self) -> dict[str, float]:
        """The diagonal's mean against the off-diagonal's, raw and relabelled."""
        n = len(self.names)
        off = ~np.eye(n, dtype=bool)
        return {"self_play": float(np.mean(np.diag(self.raw))),
                "cross_play": float(self.raw[off].mean()) if n > 1 else float("nan"),
                "cross_play_relabelled": (float(self.relabelled[off].mean()) if n > 1
                                          else float("nan"))}

    def clusters(self) -> list[list[str]]:
        """Groups of mutually compatible runs (connected components; module docstring)."""
        n = len(self.names)
        parent = list(range(n))

        def root(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        own = np.diag(self.raw)
        for i, j in itertools.combinations(range(n), 2):
            if (self.relabelled[i, j] >= self.compatible * own[i]
                    and self.relabelled[j, i] >= self.compatible * own[j]):
                parent[root(j)] = root(i)
        groups: dict[int, list[str]] = {}
        for i in range(n):
            groups.setdefault(root(i), []).append(self.names[i])
        return list(groups.values())

    def to_text(self) -> str:
        head = ["senders \\ receivers", *self.names]
        parts = [text_table(head, [[a, *map(float, row)] for a, row in
                                   zip(self.names, self.raw, strict=True)],
                            f"Cross-play, normalised reward ({self.pairing}; "
                            f"{self.episodes} episodes, seed {self.seed})"),
                 text_table(head, [[a, *map(float, row)] for a, row in
                                   zip(self.names, self.relabelled, strict=True)],
                            "After the best relabelling of the senders' words")]
        s = self.summary()
        parts.append(f"self-play {s['self_play']:.3f}; cross-play {s['cross_play']:.3f}, "
                     f"relabelled {s['cross_play_relabelled']:.3f}")
        parts.append("compatible groups (relabelled cross-play >= "
                     f"{self.compatible:g} x self-play both ways): "
                     + "; ".join("{" + ", ".join(g) + "}" for g in self.clusters()))
        return "\n\n".join(parts)

    def as_table(self) -> tuple[list[str], list[list[Any]]]:
        rows = [[f"{a} -> {b}", float(self.raw[i, j]), float(self.relabelled[i, j]),
                 ", ".join(map(str, self.permutations[i][j]))]
                for i, a in enumerate(self.names) for j, b in enumerate(self.names)]
        return ["senders -> receivers", "raw", "relabelled", "word map"], rows

    def to_dict(self) -> dict[str, Any]:
        out = super().to_dict()
        out.update(summary=self.summary(), clusters=self.clusters())
        return out

    def plot(self) -> Any:
        """The two matrices as heatmaps (a matplotlib Figure)."""
        from matplotlib.figure import Figure

        n = len(self.names)
        fig = Figure(figsize=(4 + 1.6 * n, 2 + 0.5 * n))
        for k, (matrix, title) in enumerate(((self.raw, "raw"),
                                             (self.relabelled, "relabelled"))):
            ax = fig.add_subplot(1, 2, k + 1)
            im = ax.imshow(matrix, vmin=min(0.0, float(np.min(matrix))), vmax=1.0,
                           cmap="viridis")
            ax.set_xticks(range(n), self.names, rotation=45, ha="right")
            ax.set_yticks(range(n), self.names)
            ax.set_xlabel("receivers")
            ax.set_ylabel("senders")
            ax.set_title(f"cross-play, {title}")
            for i in range(n):
                for j in range(n):
                    ax.text(j, i, f"{matrix[i, j]:.2f}", ha="center", va="center",
                            color="w" if matrix[i, j] < 0.5 else "k", fontsize=8)
            fig.colorbar(im, ax=ax, fraction=0.046)
        fig.tight_layout()
        return fig


# ----------------------------------------------------------------- playing two networks


def _bits_to_words(bits: Tensor) -> Tensor:
    shifts = torch.arange(bits.shape[-1], device=bits.device)
    return (bits.round().long() << shifts).sum(-1)


def _words_to_bits(words: Tensor, n_bits: int) -> Tensor:
    shifts = torch.arange(n_bits, device=words.device)
    return ((words.unsqueeze(-1) >> shifts) & 1).float()


class _Mixed:
    """Two actors in one episode: the agents of ``mask`` (n,) play with ``first``'s
    outputs, the others with ``second``'s; each actor keeps its own memory.  Outputs after
    the message head (a policy-gradient run's value) are dropped: nothing plays them."""

    def __init__(self, first: Any, second: Any, mask: Tensor) -> None:
        self.first = first.stepper() if hasattr(first, "stepper") else first
        self.second = second.stepper() if hasattr(second, "stepper") else second
        self.mask = mask
        self.keep = [getattr(getattr(a, "spec", None), "message_outputs", None)
                     for a in (first, second)]

    def task_gates(self, obs: Tensor) -> tuple[Any, Any]:
        return self.first.task_gates(obs), self.second.task_gates(obs)

    def __call__(self, obs: Tensor, heard: Tensor, prev_action: Tensor, state: Any,
                 prev_message: Tensor | None, task: Any, step: int = 0) -> tuple:
        h1, h2 = (None, None) if state is None else state
        t1, t2 = (None, None) if task is None else task
        q1, m1, h1 = self.first(obs, heard, prev_action, h1, prev_message, t1, step=step)
        q2, m2, h2 = self.second(obs, heard, prev_action, h2, prev_message, t2, step=step)
        if self.keep[0] is not None:
            m1, m2 = m1[..., :self.keep[0]], m2[..., :self.keep[1]]
        mask = self.mask.view(1, -1, 1)
        return torch.where(mask, q1, q2), torch.where(mask, m1, m2), (h1, h2)


class _Relabelled:
    """A game, unchanged, but for what is heard across the two runs: the agents outside
    ``group`` (n,) hear the words that the agents of ``group`` send mapped by ``word_map``
    (``word_map[w]``: what word w becomes), and the agents of ``group`` hear the others'
    words mapped back (the inverse map)."""

    def __init__(self, game: Any, word_map: Sequence[int], group: Tensor) -> None:
        self._game, self.group = game, group.view(1, -1, 1)
        self.forward = torch.as_tensor(word_map, dtype=torch.long)
        self.back = torch.argsort(self.forward)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._game, name)

    def _mapped(self, sent: Tensor, words: Tensor) -> Tensor:
        return _words_to_bits(words[_bits_to_words(sent)], sent.shape[-1]).to(sent)

    def receive(self, batch: Any, t: int, sent: Tensor | None) -> Tensor:
        if sent is None:
            return self._game.receive(batch, t, sent)
        to_others = torch.where(self.group, self._mapped(sent, self.forward), sent)
        to_group = torch.where(self.group, sent, self._mapped(sent, self.back))
        return torch.where(self.group, self._game.receive(batch, t, to_group),
                           self._game.receive(batch, t, to_others))


def _roles(game: Any, seed: int) -> tuple[Tensor, Tensor]:
    """(n,) bool: which agents are ever heard (send) and which ever hear (receive)."""
    batch = game.reset(64, torch.Generator().manual_seed(seed), split="test")
    heard = torch.stack([game.heard(batch, t) for t in range(game.n_steps)])  # (T, B, r, s)
    return heard.any(dim=(0, 1, 2)), heard.any(dim=(0, 1, 3))


def _assignments(game: Any, seed: int) -> tuple[str, list[Tensor]]:
    """How run i's and run j's networks share an episode: the pairing's name and the
    masks of the agents that play with run i's (module docstring)."""
    sends, receives = _roles(game, seed)
    if sends.any() and not (sends & receives).any() and bool((sends | receives).all()):
        return "roles", [sends]
    n = game.n_agents
    return "one agent", [torch.arange(n) == k for k in range(n)]


def _mean_reward(policy: Policy, n_episodes: int, seed: int) -> float:
    trace = play(policy, n_episodes, seed)
    return float(trace.episode_reward.mean()) / policy.game.oracle_reward()


def _together(first: Policy, second: Policy, mask: Tensor, n_episodes: int, seed: int,
              word_map: Sequence[int] | None) -> float:
    """Normalised reward of ``first`` on the agents of ``mask``, ``second`` on the rest."""
    game = first.game if word_map is None else _Relabelled(first.game, word_map, mask)
    actors = [p.actor for p in (first, second)]
    modes = [getattr(a, "training", None) for a in actors]
    for actor in actors:
        if hasattr(actor, "eval"):
            actor.eval()
    try:
        mixed = Policy(actor=_Mixed(actors[0], actors[1], mask), game=game,
                       method=second.method, dru=second.dru, name="cross-play")
        return _mean_reward(mixed, n_episodes, seed)
    finally:
        for actor, mode in zip(actors, modes, strict=True):
            if mode is not None:
                actor.train(mode)


def _words_sent(trace: Any, senders: Tensor) -> tuple[Tensor, Tensor]:
    """The words the agents of a recorded greedy ``trace`` send (T-1, B, n), and where an
    agent of ``senders`` sends one that someone hears at the next step (T-1, B, n) bool."""
    words = _bits_to_words(trace.records["messages"])[:-1]
    heard = trace.records["heard"][1:].any(dim=2)  # (T-1, B, n): agent s heard next step
    return words, heard & trace.alive[:-1].unsqueeze(-1) & senders.view(1, 1, -1)


def _matching(a: tuple[Tensor, Tensor], b: tuple[Tensor, Tensor],
              n_words: int) -> tuple[int, ...]:
    """The word map of most agreement between two runs' words on the same episodes."""
    (words_a, where_a), (words_b, where_b) = a, b
    both = where_a & where_b
    counts = np.zeros((n_words, n_words))
    np.add.at(counts, (words_a[both].numpy(), words_b[both].numpy()), 1)
    rows, cols = linear_sum_assignment(counts, maximize=True)
    mapping = dict(zip(rows.tolist(), cols.tolist(), strict=True))
    return tuple(mapping[u] for u in range(n_words))


def word_map(first: Policy, second: Policy, n_episodes: int = 1000, seed: int = 0,
             senders: Tensor | None = None) -> tuple[int, ...]:
    """The relabelling of ``first``'s words that matches ``second``'s code: on the same
    episodes, how often ``first``'s senders send word u where ``second``'s send word v;
    the assignment u -> v of most agreement (Hungarian).  ``map[u]`` is u's new word."""
    game = first.game
    if senders is None:
        senders = torch.ones(game.n_agents, dtype=torch.bool)
    with torch.inference_mode():
        a, b = (_words_sent(play(p, n_episodes, seed, record=True), senders)
                for p in (first, second))
    return _matching(a, b, 2 ** game.message_bits)


def _check_compatible(policies: Sequence[Policy], names: Sequence[str]) -> None:
    """One game, and message heads of one kind: the same width (a word channel scores
    ``2**bits`` words, a bit channel outputs ``bits`` values) and the same inputs (RIAL
    reads its own previous word, the others do not)."""
    first = policies[0]

    def head(policy: Policy) -> tuple[Any, Any]:
        spec = getattr(policy.actor, "spec", None)
        return (getattr(spec, "message_outputs", None),
                getattr(spec, "own_message_input", None))

    for policy, name in zip(policies[1:], names[1:], strict=True):
        require(type(policy.game) is type(first.game)
                and policy.game.config() == first.game.config(),
                f"cross-play needs runs of one game: {names[0]} plays "
                f"{type(first.game).__name__} {first.game.config()}, {name} "
                f"{type(policy.game).__name__} {policy.game.config()}")
        (width, own), (theirs, their_own) = head(first), head(policy)
        require(width == theirs,
                f"cross-play needs message heads of one width: {names[0]} ({first.method}) "
                f"has {width} message outputs, {name} ({policy.method}) {theirs}")
        require(own == their_own,
                f"cross-play needs message heads of one kind: {names[0]} ({first.method}) "
                f"{'reads' if own else 'does not read'} its own previous word, {name} "
                f"({policy.method}) {'does' if their_own else 'does not'}")


def cross_play(sources: Sequence[Any], names: Sequence[str] | None = None,
               n_episodes: int = 1000, seed: int = 0,
               compatible: float = 0.9) -> CrossPlay:
    """The cross-play of runs (module docstring).

    Parameters
    ----------
    sources : sequence of Policy or Checkpoint
        Two or more trained policies of one game with message heads of one kind.
    names : sequence of str, optional
        Their names (default ``run0``, ``run1``, ...).
    n_episodes, seed : int
        The greedy held-out episodes every pair plays (those of ``evaluate``).
    compatible : float
        The fraction of self-play that relabelled cross-play must reach both ways for
        two runs to be compatible (the clusters).

    Returns
    -------
    CrossPlay
    """
    policies = [as_policy(s) for s in sources]
    require(len(policies) >= 1, "cross-play needs at least one run")
    names = tuple(names) if names is not None else tuple(f"run{k}" for k in
                                                         range(len(policies)))
    require(len(names) == len(policies), "one name per run")
    require(isinstance(n_episodes, int) and n_episodes > 0,
            f"episodes must be a positive integer, got {n_episodes!r}")
    require(0 < compatible <= 1, f"compatible must be in (0, 1], got {compatible!r}")
    _check_compatible(policies, names)
    pairing, masks = _assignments(policies[0].game, seed)
    senders = masks[0] if pairing == "roles" else torch.ones_like(masks[0])
    n, n_words = len(policies), 2 ** policies[0].game.message_bits
    identity = tuple(range(n_words))
    raw, relabelled = np.zeros((n, n)), np.zeros((n, n))
    maps = [[identity] * n for _ in range(n)]
    with torch.inference_mode():
        # self-play, the run's own evaluation, and the words each run sends: one recorded
        # play of each run on the episodes every pair plays
        own = [play(p, n_episodes, seed, record=True) for p in policies]
        words = [_words_sent(trace, senders) for trace in own]
        for i, trace in enumerate(own):
            raw[i, i] = relabelled[i, i] = (float(trace.episode_reward.mean())
                                            / policies[i].game.oracle_reward())
        for i, j in itertools.permutations(range(n), 2):
            raw[i, j] = np.mean([_together(policies[i], policies[j], m, n_episodes, seed, None)
                                 for m in masks])
            maps[i][j] = _matching(words[i], words[j], n_words)
            relabelled[i, j] = (raw[i, j] if maps[i][j] == identity else np.mean(
                [_together(policies[i], policies[j], m, n_episodes, seed, maps[i][j])
                 for m in masks]))
    return CrossPlay(names=names, raw=raw, relabelled=relabelled,
                     permutations=tuple(tuple(row) for row in maps), pairing=pairing,
                     senders=tuple(int(a) for a in np.flatnonzero(senders.numpy())),
                     episodes=n_episodes, seed=seed, compatible=compatible)
