"""Protocols across seeds: are two records' protocols the same up to relabelling?

A sender's *code* is ``P(message | context)``: the context is what it sees when it speaks
(the step, its observed features and the message it heard then), the message its symbols.
Two codes are the same protocol when, after the best one-to-one relabelling of one's
messages, the two say the same thing in the same contexts.  :func:`compare_protocols` finds
that relabelling (and, for several senders, which sender of one record plays which of the
other) and measures the agreement under it against the agreement the same relabelling
would reach by chance; :func:`cluster_protocols` groups many records (seeds, methods) by
protocol (:func:`protocolscope.reports.runs.compare_runs` does both for checkpoints, run
directories or ``.npz`` records).  Nothing here names a game: every record is read
through ``Episodes.features``, ``Episodes.received_from`` and ``Episodes.messages``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from protocolscope.analysis.metrics import check_agent, heard_mask
from protocolscope.analysis.readable import Readable, plain
from protocolscope.episodes import Episodes
from protocolscope.errors import require

if TYPE_CHECKING:
    from matplotlib.figure import Figure

AGENT_MODES = ("match", "same", "pool")
#: chance-corrected agreement from which two codes count as the same protocol
SAME_THRESHOLD = 0.5


@dataclass(frozen=True)
class SenderCode(Readable):
    """One sender's messages by context (the result of :func:`sender_code`).

    Attributes
    ----------
    contexts : tuple of tuple
        The distinct contexts: ``(step, feature values ..., heard symbols ...)``.
    words : tuple of str
        The distinct messages, symbols joined by ``"."``.
    counts : numpy.ndarray
        (contexts, words) how often each message was sent in each context.
    agent : int or None
        The sender (None: all senders pooled).
    features : tuple of str
        The features in the context.
    """

    contexts: tuple[tuple[Any, ...], ...]
    words: tuple[str, ...]
    counts: NDArray[np.int64]
    agent: int | None
    features: tuple[str, ...]

    @property
    def n_samples(self) -> int:
        return int(self.counts.sum())


def _plain(x: Any) -> Any:
    return x.item() if isinstance(x, np.generic) else x


def sender_code(
    episodes: Episodes,
    agent: int | None = None,
    features: Sequence[str] | None = None,
    with_heard: bool = True,
) -> SenderCode:
    """``P(message | context)`` counts of one sender over its heard messages.

    Parameters
    ----------
    episodes : Episodes
        Any record.
    agent : int, optional
        The sender (default: all senders pooled, for shared-parameter agents).
    features : sequence of str, optional
        The features that make the context (default: ``episodes.observed_features``).
    with_heard : bool, default True
        Add what the sender heard at that step to the context (a switch prisoner's bulb
        depends on the bulb it found).

    Returns
    -------
    SenderCode
    """
    check_agent(episodes, agent)
    names = tuple(episodes.observed_features if features is None else features)
    unknown = [n for n in names if n not in episodes.features]
    require(not unknown, f"unknown feature {unknown[0] if unknown else ''!r}; these episodes "
                         f"have {', '.join(sorted(episodes.features)) or 'none'}")
    mask = heard_mask(episodes, agent)
    e, t, a = np.nonzero(mask)
    parts = [t[:, None]]
    parts += [np.asarray(episodes.features[n])[e, t, a].reshape(len(e), -1) for n in names]
    if with_heard:
        parts.append(np.asarray(episodes.received)[e, t, a].reshape(len(e), -1))
    ctx_rows = np.concatenate([p.astype(np.float64) for p in parts], axis=1)
    ctx_keys, ctx_index = np.unique(ctx_rows, axis=0, return_inverse=True)
    msgs = np.asarray(episodes.messages)[e, t, a].astype(np.int64).reshape(len(e), -1)
    word_keys, word_index = np.unique(msgs, axis=0, return_inverse=True)
    counts = np.zeros((len(ctx_keys), len(word_keys)), dtype=np.int64)
    np.add.at(counts, (ctx_index.reshape(-1), word_index.reshape(-1)), 1)
    contexts = tuple(tuple(_plain(v) for v in row) for row in ctx_keys)
    words = tuple(".".join(str(int(v)) for v in row) for row in word_keys)
    return SenderCode(contexts=contexts, words=words, counts=counts, agent=agent, features=names)


@dataclass(frozen=True)
class CodeAgreement(Readable):
    """How well two senders' codes agree after the best relabelling (:func:`code_agreement`).

    Attributes
    ----------
    agreement : float
        ``sum_x w(x) sum_m P_a(m | x) P_b(pi(m) | x)``: the probability that, in the same
        context, the relabelled message of ``a`` equals the message of ``b`` (each drawn
        from its code).  For deterministic codes, the fraction of contexts on which they
        agree.
    chance : float
        The same relabelled agreement if each code ignored the context (its messages drawn
        from its overall distribution): the baseline of a permutation of the messages.
    kappa : float
        ``(agreement - chance) / (1 - chance)``, Cohen's kappa: 1 for the same code, about
        0 for codes that share nothing beyond chance.  When both codes are constant
        (``chance = 1``) it is 1.
    relabelling : dict of str to str
        ``a``'s message -> ``b``'s message, one to one (messages left over are unmatched).
    coverage : float
        The share of both codes' samples whose context occurs in both.
    n_contexts : int
        Contexts that occur in both.
    """

    agreement: float
    chance: float
    kappa: float
    relabelling: dict[str, str]
    coverage: float
    n_contexts: int


def code_agreement(a: SenderCode, b: SenderCode) -> CodeAgreement:
    """Best one-to-one relabelling of ``a``'s messages onto ``b``'s, and the agreement under it.

    Over the contexts ``x`` that occur in both codes, weighted by ``w(x)``, the mean of
    their frequencies in the two (normalised), the confusion ``C[m, m'] = sum_x w(x)
    P_a(m | x) P_b(m' | x)`` is maximised over one-to-one maps ``pi`` (Hungarian algorithm,
    ``scipy.optimize.linear_sum_assignment``); see :class:`CodeAgreement`.

    Parameters
    ----------
    a, b : SenderCode
        Codes over the same features.

    Returns
    -------
    CodeAgreement
    """
    require(a.features == b.features,
            f"the codes use different context features ({a.features} and {b.features})")
    index_b = {ctx: i for i, ctx in enumerate(b.contexts)}
    common = [(i, index_b[ctx]) for i, ctx in enumerate(a.contexts) if ctx in index_b]
    if not common:
        return CodeAgreement(math.nan, math.nan, math.nan, {}, 0.0, 0)
    ia, ib = (np.array(x) for x in zip(*common, strict=True))
    na, nb = a.counts.sum(axis=1).astype(float), b.counts.sum(axis=1).astype(float)
    share_a, share_b = na[ia] / na.sum(), nb[ib] / nb.sum()
    coverage = float((share_a.sum() + share_b.sum()) / 2)
    w = (share_a + share_b) / (share_a + share_b).sum()
    pa = a.counts[ia] / na[ia, None]
    pb = b.counts[ib] / nb[ib, None]
    confusion = (w[:, None] * pa).T @ pb  # (words a, words b)
    rows, cols = linear_sum_assignment(confusion, maximize=True)
    agreement = float(confusion[rows, cols].sum())
    marg_a, marg_b = w @ pa, w @ pb
    chance = float((marg_a[rows] * marg_b[cols]).sum())
    if chance < 1 - 1e-12:
        kappa = (agreement - chance) / (1 - chance)
    else:
        kappa = 1.0 if agreement > 1 - 1e-12 else 0.0
    relabelling = {a.words[r]: b.words[c] for r, c in zip(rows, cols, strict=True)}
    return CodeAgreement(agreement=agreement, chance=chance, kappa=float(kappa),
                         relabelling=relabelling, coverage=coverage, n_contexts=len(common))


@dataclass(frozen=True)
class ProtocolComparison(Readable):
    """Two records' protocols compared (the result of :func:`compare_protocols`).

    Attributes
    ----------
    same : bool
        Every matched pair of senders agrees with ``kappa >= threshold`` and the two
        records have the same number of senders.
    kappa, agreement, chance : float
        Of the worst-matched pair of senders (the weakest link).
    agent_map : dict of int to int
        Sender of the first record -> sender of the second (``{-1: -1}`` when pooled).
    pairs : dict of int to CodeAgreement
        The comparison of each matched sender of the first record.
    threshold : float
        The kappa from which codes count as the same.
    features : tuple of str
        The context features.
    """

    same: bool
    kappa: float
    agreement: float
    chance: float
    agent_map: dict[int, int]
    pairs: dict[int, CodeAgreement]
    threshold: float
    features: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable values."""
        return plain({"same": self.same, "kappa": self.kappa, "agreement": self.agreement,
                      "chance": self.chance, "agent_map": self.agent_map,
                      "pairs": {k: {"kappa": p.kappa, "agreement": p.agreement,
                                    "chance": p.chance, "relabelling": p.relabelling,
                                    "coverage": p.coverage} for k, p in self.pairs.items()},
                      "threshold": self.threshold, "features": self.features})


def _senders(episodes: Episodes) -> list[int]:
    used = heard_mask(episodes, refuse_none=False).any(axis=(0, 1))
    return [int(a) for a in np.flatnonzero(used)]


def _common_features(a: Episodes, b: Episodes, features: Sequence[str] | None) -> tuple[str, ...]:
    if features is not None:
        return tuple(features)
    return tuple(sorted(set(a.observed_features) & set(b.observed_features)))


def compare_protocols(
    a: Episodes,
    b: Episodes,
    features: Sequence[str] | None = None,
    agents: str = "match",
    threshold: float = SAME_THRESHOLD,
    with_heard: bool = True,
) -> ProtocolComparison:
    """Are the protocols of two records the same up to relabelling of the messages?

    Each sender's code (:func:`sender_code`) of ``a`` is compared with a sender's code of
    ``b`` (:func:`code_agreement`).  With ``agents="match"`` the senders are paired to
    maximise the total kappa (a game whose agents are interchangeable may have one run's
    agent 1 do what the other's agent 2 does); ``"same"`` pairs agent ``i`` with agent
    ``i``; ``"pool"`` treats all senders of a record as one (shared parameters).

    Parameters
    ----------
    a, b : Episodes
        Records of the same game.
    features : sequence of str, optional
        Context features (default: the observed features both records have).
    agents : {"match", "same", "pool"}, default "match"
    threshold : float, default 0.5
        The kappa from which two codes count as the same.
    with_heard : bool, default True
        Put the heard message into the context.

    Returns
    -------
    ProtocolComparison
    """
    require(agents in AGENT_MODES, f"agents must be one of {', '.join(AGENT_MODES)}, "
                                   f"got {agents!r}")
    _check_threshold(threshold)
    names = _common_features(a, b, features)
    if agents == "pool":
        pair = code_agreement(sender_code(a, None, names, with_heard),
                              sender_code(b, None, names, with_heard))
        pairs, agent_map = {-1: pair}, {-1: -1}
        same_count = True
    else:
        sa, sb = _senders(a), _senders(b)
        require(sa and sb, "no message is heard in "
                + ("either record" if not (sa or sb) else "one of the records")
                + ": there is no code to compare (the agents do not communicate, or not yet)")
        codes_a = {s: sender_code(a, s, names, with_heard) for s in sa}
        codes_b = {s: sender_code(b, s, names, with_heard) for s in sb}
        table = {(i, j): code_agreement(codes_a[i], codes_b[j]) for i in sa for j in sb
                 if agents == "match" or i == j}
        if agents == "match":
            score = np.array([[np.nan_to_num(table[i, j].kappa, nan=-1.0) for j in sb]
                              for i in sa])
            rows, cols = linear_sum_assignment(score, maximize=True)
            agent_map = {sa[r]: sb[c] for r, c in zip(rows, cols, strict=True)}
        else:
            agent_map = {i: i for i in sa if i in sb}
        pairs = {i: table[i, j] for i, j in agent_map.items()}
        same_count = len(sa) == len(sb) == len(agent_map)
    kappas = np.array([p.kappa for p in pairs.values()])
    worst = min(pairs, key=lambda k: np.nan_to_num(pairs[k].kappa, nan=-np.inf))
    kappa = float(kappas.min()) if len(kappas) and np.all(np.isfinite(kappas)) else math.nan
    same = bool(same_count and math.isfinite(kappa) and kappa >= threshold)
    return ProtocolComparison(same=same, kappa=kappa, agreement=pairs[worst].agreement,
                              chance=pairs[worst].chance, agent_map=agent_map, pairs=pairs,
                              threshold=threshold, features=names)


@dataclass(frozen=True)
class ProtocolClusters(Readable):
    """Records grouped by protocol (the result of :func:`cluster_protocols`).

    Attributes
    ----------
    names : tuple of str
        The records, in the order given.
    labels : numpy.ndarray
        (R,) protocol of each record, numbered 0, 1, ... in order of first appearance.
    kappa : numpy.ndarray
        (R, R) the pairwise kappa of :func:`compare_protocols` (1 on the diagonal).
    same : numpy.ndarray
        (R, R) bool: the pairwise verdicts.
    comparisons : dict
        ``(i, j) -> ProtocolComparison`` for ``i < j``.
    threshold : float
    behaviour : dict
        ``(i, j) -> BehaviourAgreement`` for ``i < j`` (:func:`compare_behaviour`), where
        the two records are the same episodes; empty unless asked for.
    """

    names: tuple[str, ...]
    labels: NDArray[np.int64]
    kappa: NDArray[np.float64]
    same: NDArray[np.bool_]
    comparisons: dict[tuple[int, int], ProtocolComparison] = field(repr=False)
    threshold: float = SAME_THRESHOLD
    behaviour: dict[tuple[int, int], BehaviourAgreement] = field(default_factory=dict,
                                                                repr=False)

    @property
    def n_protocols(self) -> int:
        return int(self.labels.max()) + 1 if len(self.labels) else 0

    def groups(self) -> list[list[str]]:
        """The names of each protocol's records."""
        return [[n for n, lab in zip(self.names, self.labels, strict=True) if lab == k]
                for k in range(self.n_protocols)]

    def to_text(self) -> str:
        """One line per protocol; then, when measured, one per pair: what is said against
        what the listeners do."""
        lines = [f"protocol {k + 1}: {', '.join(g)}" for k, g in enumerate(self.groups())]
        if self.behaviour:
            lines.append("pair: kappa of what is said | of what the listeners do (shuffled "
                         "baseline)")
            for (i, j), b in sorted(self.behaviour.items()):
                lines.append(f"  {self.names[i]} ~ {self.names[j]}: {self.kappa[i, j]:.3f} | "
                             f"{b.kappa:.3f} ({b.baseline_mean:.3f} +- {b.baseline_std:.3f})")
        return "\n".join(lines)

    def plot(self) -> Figure:
        """Heatmap of the pairwise kappa, records ordered by protocol."""
        from matplotlib.figure import Figure

        order = np.argsort(self.labels, kind="stable")
        r = len(order)
        fig = Figure(figsize=(2.5 + 0.45 * r, 1.8 + 0.45 * r), layout="constrained")
        ax = fig.add_subplot()
        image = ax.imshow(self.kappa[np.ix_(order, order)], vmin=0, vmax=1, cmap="viridis")
        labels = [f"{self.names[i]} [{self.labels[i] + 1}]" for i in order]
        ax.set_xticks(range(r), labels, rotation=60, ha="right", fontsize=7)
        ax.set_yticks(range(r), labels, fontsize=7)
        for (i, j), v in np.ndenumerate(self.kappa[np.ix_(order, order)]):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=6,
                        color="black" if v > 0.5 else "white")
        ax.set_title(f"protocol agreement (kappa); {self.n_protocols} protocol(s)", fontsize=9)
        fig.colorbar(image, ax=ax, label="kappa")
        return fig


def cluster_protocols(
    records: Mapping[str, Episodes],
    features: Sequence[str] | None = None,
    agents: str = "match",
    threshold: float = SAME_THRESHOLD,
    with_heard: bool = True,
) -> ProtocolClusters:
    """Group records by protocol: average-linkage clustering of ``1 - kappa``, cut at
    ``1 - threshold``.

    Two records end up together when their average kappa with each other's group is at
    least ``threshold``; with clearly separated protocols (kappa near 1 within, near 0
    across) this is the same as grouping the pairs that :func:`compare_protocols` calls
    the same.

    Parameters
    ----------
    records : mapping of str to Episodes
        Records of one game (seeds, methods), by name.
    features, agents, threshold, with_heard
        As for :func:`compare_protocols`.

    Returns
    -------
    ProtocolClusters
    """
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    names = tuple(records)
    require(len(names) >= 1, "cluster_protocols needs at least one record")
    _check_threshold(threshold)  # also with one record, which is compared with nothing
    eps = [records[n] for n in names]
    r = len(names)
    kappa = np.eye(r)
    same = np.eye(r, dtype=bool)
    comparisons = {}
    for i in range(r):
        for j in range(i + 1, r):
            c = compare_protocols(eps[i], eps[j], features, agents, threshold, with_heard)
            comparisons[i, j] = c
            kappa[i, j] = kappa[j, i] = c.kappa
            same[i, j] = same[j, i] = c.same
    if r == 1:
        labels = np.zeros(1, dtype=np.int64)
    else:
        dist = 1.0 - np.nan_to_num(kappa, nan=-1.0)
        np.fill_diagonal(dist, 0.0)
        tree = linkage(squareform(np.clip(dist, 0.0, 2.0), checks=False), method="average")
        raw = fcluster(tree, t=1.0 - threshold, criterion="distance")
        first: dict[int, int] = {}
        labels = np.array([first.setdefault(int(x), len(first)) for x in raw], dtype=np.int64)
    return ProtocolClusters(names=names, labels=labels, kappa=kappa, same=same,
                            comparisons=comparisons, threshold=threshold)


@dataclass(frozen=True)
class BehaviourAgreement(Readable):
    """Do two records' listeners act the same on the same episodes? (:func:`compare_behaviour`)

    Attributes
    ----------
    kappa : float
        Cohen's kappa of the two records' actions over the listeners' decisions (the steps
        at which an agent has heard a message), listeners paired by ``agent_map``: 1 when
        they always act alike, about 0 when no more than their action frequencies predict.
    agreement, chance : float
        The fraction of decisions with the same action, and what two independent players
        with these action frequencies would reach.
    baseline_mean, baseline_std : float
        Kappa (mean, sample std) with the second record's episodes shuffled, ``n_shuffles``
        times: listeners that act alike whatever they heard score high here too.
    n_decisions : int
        Decisions compared (episode, step and listener, alive in both records).
    agent_map : dict
        ``{listener of a: listener of b}``.
    same : bool
        ``kappa >= threshold``.
    threshold : float
    """

    kappa: float
    agreement: float
    chance: float
    baseline_mean: float
    baseline_std: float
    n_decisions: int
    agent_map: dict[int, int]
    same: bool
    threshold: float = SAME_THRESHOLD


def _kappa(x: NDArray[np.int64], y: NDArray[np.int64]) -> tuple[float, float, float]:
    """(kappa, agreement, chance) of two label arrays."""
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    agreement = float(np.mean(x == y))
    labels = np.union1d(x, y)
    px = np.array([np.mean(x == v) for v in labels])
    py = np.array([np.mean(y == v) for v in labels])
    chance = float(px @ py)
    if chance < 1 - 1e-12:
        return (agreement - chance) / (1 - chance), agreement, chance
    return (1.0 if agreement > 1 - 1e-12 else 0.0), agreement, chance


def _listeners(ep: Episodes) -> list[int]:
    require(ep.received_from is not None and "actions" not in ep.missing,
            "comparing behaviour needs actions and received_from in both records")
    heard = (ep.received_from >= 0) & ep.alive[:, :, None]
    return [i for i in range(ep.n_agents) if heard[:, :, i].any()]


def compare_behaviour(a: Episodes, b: Episodes, agents: str = "match", n_shuffles: int = 20,
                      seed: int = 0, threshold: float = SAME_THRESHOLD) -> BehaviourAgreement:
    """Whether two records' listeners act the same on the same episodes.

    ``a`` and ``b`` must be the same episodes (the same game, seed and count: their
    features agree at the first step), played by two policies.  A decision is an
    (episode, step, listener) at which the listener has heard a message and the step
    happened in both records.  ``agents="match"`` pairs the listeners of ``b`` with those
    of ``a`` to agree best (one to one, Hungarian on kappa), ``"same"`` by index.

    Returns
    -------
    BehaviourAgreement
    """
    require(agents in ("match", "same"), f"agents must be 'match' or 'same', got {agents!r}")
    require(isinstance(n_shuffles, int) and n_shuffles >= 2,
            f"n_shuffles must be an integer >= 2, got {n_shuffles!r}")
    _check_threshold(threshold)
    require(a.game == b.game and a.n_episodes == b.n_episodes and a.n_agents == b.n_agents,
            f"these are not the same episodes: {a.game} x {a.n_episodes} against "
            f"{b.game} x {b.n_episodes}")
    for key in set(a.features) & set(b.features):
        require(np.array_equal(a.features[key][:, 0], b.features[key][:, 0]),
                f"these are not the same episodes (feature {key!r} differs at the first "
                "step): sample both with the same seed and episode count")
    la, lb = _listeners(a), _listeners(b)
    require(la and lb, "no listener has heard a message in these records")

    def decisions(i: int, j: int, order: NDArray[np.int64] | None = None):
        bb = b.actions[:, :, j] if order is None else b.actions[order, :, j]
        ok = ((a.received_from[:, :, i] >= 0) & a.alive
              & (b.alive if order is None else b.alive[order]))
        return a.actions[:, :, i][ok], bb[ok]

    if agents == "same":
        require(la == lb, f"the listeners differ: {la} against {lb}")
        pairs = list(zip(la, lb, strict=True))
    else:
        score = np.array([[np.nan_to_num(_kappa(*decisions(i, j))[0], nan=-1.0) for j in lb]
                          for i in la])
        rows, cols = linear_sum_assignment(-score)
        pairs = [(la[r], lb[c]) for r, c in zip(rows, cols, strict=True)]

    def pooled(order: NDArray[np.int64] | None = None) -> tuple[float, float, float, int]:
        xs, ys = zip(*(decisions(i, j, order) for i, j in pairs), strict=True)
        x, y = np.concatenate(xs), np.concatenate(ys)
        return (*_kappa(x, y), len(x))

    kappa, agreement, chance, n = pooled()
    rng = np.random.default_rng(seed)
    shuffled = np.array([pooled(rng.permutation(a.n_episodes))[0] for _ in range(n_shuffles)])
    return BehaviourAgreement(
        kappa=float(kappa), agreement=agreement, chance=chance,
        baseline_mean=float(np.nanmean(shuffled)), baseline_std=float(np.nanstd(shuffled, ddof=1)),
        n_decisions=int(n), agent_map={int(i): int(j) for i, j in pairs},
        same=bool(kappa >= threshold), threshold=float(threshold))


def _check_threshold(threshold: float) -> None:
    require(isinstance(threshold, (int, float, np.floating, np.integer))
            and 0 < threshold <= 1, f"threshold must be in (0, 1], got {threshold!r}")


#: run-directory readers moved to the layer above (:mod:`protocolscope.reports.runs`)
