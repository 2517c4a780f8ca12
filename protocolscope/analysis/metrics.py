"""The emergent-communication literature's protocol metrics, on any :class:`Episodes`.

Every metric reads the messages that are actually heard (``Episodes.heard_messages``; every
alive message when the record does not say who heard what), the features of their senders
(``Episodes.features``) and the actions; none needs a network, so they run on the records
of any trainer (:meth:`Episodes.from_arrays`).  Each returns a :class:`MetricResult` with,
where one makes sense, a baseline: the same statistic after the messages are permuted across
samples (which keeps both marginals and destroys any dependence).

Positive signalling (Lowe et al. 2019, "On the pitfalls of measuring emergent
communication"): :func:`message_entropy`, :func:`distinct_messages`,
:func:`speaker_consistency` (MI between a speaker's message and its own action) and
:func:`signalling_information` (MI between a message and a feature of its sender).
Positive listening: :func:`instantaneous_coordination` (MI between a message and the
listener's next action, optionally given the listener's own features; the interventional
CIC is :func:`protocolscope.analysis.causal_influence`).
Compositionality of multi-symbol codes: :func:`topographic_similarity` (Brighton & Kirby
2006), :func:`positional_disentanglement` and :func:`bag_of_symbols_disentanglement`
(Chaabouni et al. 2020), :func:`context_independence` (Bogin et al. 2018).  The ``*_score``
functions compute each of those four on plain arrays.  :func:`protocol_metrics` computes
every metric that applies.  docs/analysis.md states each definition and what it does not show.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.distance import pdist
from scipy.stats import spearmanr

from protocolscope.analysis.estimators import as_labels, entropy_bits, mi_from_labels
from protocolscope.analysis.readable import Readable, plain
from protocolscope.episodes import Episodes
from protocolscope.errors import require

UNITS = ("step", "episode", "auto")
#: symbols of a message position that holds nothing (unit="episode": steps not heard)
PAD = -1


# ---------------------------------------------------------------------------------------------
# results and samples
# ---------------------------------------------------------------------------------------------


#: the columns of a metric's table row (:meth:`MetricResult.as_table`)
TABLE_COLUMNS = ["metric", "value", "baseline", "baseline std", "excess", "unit", "n", "note"]


def _row(name: str, r: MetricResult) -> list[Any]:
    return [name, r.value, r.baseline_mean, r.baseline_std, r.excess, r.unit, r.n_samples,
            f"upper bound {r.upper_bound:.4g}" if math.isfinite(r.upper_bound) else ""]


@dataclass(frozen=True)
class MetricResult(Readable):
    """One metric and its permutation baseline.

    Attributes
    ----------
    name : str
        The metric (``"speaker_consistency"``, ``"topographic_similarity"`` ...).
    value : float
        The metric on the samples (NaN when undefined, e.g. constant messages).
    baseline_mean, baseline_std : float
        Mean and sample standard deviation of the metric over ``n_shuffles`` random
        permutations of the messages across samples; NaN where no baseline makes sense.
    n_samples : int
        Samples the metric is computed on.
    upper_bound : float
        The largest value possible on these samples (``H(feature)`` for an information,
        1 for the scores); NaN if none is known.
    unit : str
        ``"bits"``, ``"count"`` or ``"score"``.
    shuffled : numpy.ndarray
        The metric on each permutation.
    detail : dict
        Extra numbers of the metric (what was sampled, which features).
    """

    name: str
    value: float
    baseline_mean: float
    baseline_std: float
    n_samples: int
    upper_bound: float
    unit: str
    shuffled: NDArray[np.float64] = field(repr=False)
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def excess(self) -> float:
        """``value - baseline_mean`` (NaN without a baseline)."""
        return self.value - self.baseline_mean

    @property
    def z(self) -> float:
        """``excess / baseline_std`` (inf when the baseline never varies and value exceeds it)."""
        if not math.isfinite(self.excess):
            return math.nan
        if self.baseline_std > 0:
            return self.excess / self.baseline_std
        return 0.0 if self.excess == 0 else math.copysign(math.inf, self.excess)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (NaN becomes ``None``), without ``shuffled``."""
        out = {k: v for k, v in asdict(self).items() if k != "shuffled"}
        out["excess"] = self.excess
        return plain(out)

    def as_table(self) -> tuple[list[str], list[list[Any]]]:
        """One row: the metric beside its shuffled baseline."""
        return TABLE_COLUMNS, [_row(self.name, self)]


@dataclass(frozen=True)
class MessageSamples(Readable):
    """The messages a metric reads, one row per sample (:func:`message_samples`).

    Attributes
    ----------
    messages : numpy.ndarray
        (N, L) int64 symbols; with ``unit="episode"`` the concatenation over the steps
        (``T * L`` positions) with :data:`PAD` at steps whose message nobody heard.
    episode, step, agent : numpy.ndarray
        (N,) where each sample comes from (``step``: the step sent; with
        ``unit="episode"`` the first step heard).
    features : dict of str to numpy.ndarray
        Each feature of the sender at that (episode, step): (N,) or (N, k).
    actions : numpy.ndarray
        (N,) the sender's own action at that step.
    unit : str
        ``"step"`` or ``"episode"``.
    """

    messages: NDArray[np.int64]
    episode: NDArray[np.int64]
    step: NDArray[np.int64]
    agent: NDArray[np.int64]
    features: dict[str, NDArray]
    actions: NDArray[np.int64]
    unit: str

    @property
    def n(self) -> int:
        return int(self.messages.shape[0])


def check_agent(episodes: Episodes, agent: int | None) -> None:
    require(agent is None or (isinstance(agent, (int, np.integer)) and not isinstance(agent, bool)
                              and 0 <= agent < episodes.n_agents),
            f"agent must be None (every sender) or an integer in 0..{episodes.n_agents - 1}, "
            f"got {agent!r}")


def heard_mask(episodes: Episodes, agent: int | None = None,
               refuse_none: bool = True) -> NDArray[np.bool_]:
    """(E, T, n) bool: the messages the metrics read, from ``agent`` only when given: the
    heard ones (:meth:`Episodes.heard_messages`), or every alive one for a record without
    routing.  With ``refuse_none``, a record in which none is heard is refused."""
    if episodes.received_from is not None:
        mask = episodes.heard_messages()
    else:
        mask = np.broadcast_to(np.asarray(episodes.alive, bool)[:, :, None],
                               episodes.actions.shape).copy()
    if agent is not None:
        keep = np.zeros(episodes.n_agents, dtype=bool)
        keep[agent] = True
        mask &= keep[None, None, :]
    require(not refuse_none or bool(mask.any()), "these episodes hold no message that is heard"
            + ("" if agent is None else f" from agent {agent}"))
    return mask


def resolve_unit(episodes: Episodes, unit: str = "auto", agent: int | None = None) -> str:
    """``"step"`` or ``"episode"``: what one sample of a compositionality metric is.

    ``"auto"`` picks ``"episode"`` (a sender's code word over all the steps it is heard, as
    in Multi-Step MNIST) when the senders are heard at more than one step per episode and
    their features do not change within an episode, and ``"step"`` otherwise.
    """
    require(unit in UNITS, f"unit must be one of {', '.join(UNITS)}, got {unit!r}")
    if unit != "auto":
        return unit
    mask = heard_mask(episodes, refuse_none=False)
    if agent is not None:
        mask = mask[:, :, [agent]]
    per_sender = mask.sum(axis=1)
    if not (per_sender[per_sender > 0] > 1).any():
        return "step"
    for values in episodes.features.values():
        v = np.asarray(values)
        first = v[:, :1]
        same = (v == first).reshape(v.shape[0], v.shape[1], v.shape[2], -1).all(axis=3)
        if agent is not None:
            same = same[:, :, [agent]]
        if not same[mask].all():
            return "step"
    return "episode"


def message_samples(
    episodes: Episodes, agent: int | None = None, unit: str = "step"
) -> MessageSamples:
    """The messages behind the metrics: one sample per heard message, or per sender and episode.

    Parameters
    ----------
    episodes : Episodes
        Any record.  Only the messages somebody hears count (``Episodes.heard_messages``);
        a record without ``received_from`` counts every message of an alive step.
    agent : int, optional
        Only this sender's messages (default: every sender's, pooled).
    unit : {"step", "episode", "auto"}, default "step"
        ``"step"``: one sample per message (episode, step, sender); ``"episode"``: one per
        (episode, sender) heard at least once, its code word over all steps; ``"auto"``:
        see :func:`resolve_unit`.

    Returns
    -------
    MessageSamples
    """
    check_agent(episodes, agent)
    unit = resolve_unit(episodes, unit, agent)
    mask = heard_mask(episodes, agent)
    msgs = np.asarray(episodes.messages).astype(np.int64)
    if unit == "step":
        e, t, a = np.nonzero(mask)
        rows = msgs[e, t, a]
    else:
        senders = mask.any(axis=1)  # (E, n)
        e, a = np.nonzero(senders)
        t = np.argmax(mask[e, :, a], axis=1)
        padded = np.where(mask[..., None], msgs, PAD)  # (E, T, n, L)
        rows = padded[e, :, a].reshape(len(e), -1)
    feats = {k: np.asarray(v)[e, t, a] for k, v in episodes.features.items()}
    return MessageSamples(messages=rows.astype(np.int64), episode=e.astype(np.int64),
                          step=t.astype(np.int64), agent=a.astype(np.int64), features=feats,
                          actions=np.asarray(episodes.actions)[e, t, a].astype(np.int64),
                          unit=unit)


# ---------------------------------------------------------------------------------------------
# information
# ---------------------------------------------------------------------------------------------


def _check_shuffles(n_shuffles: int) -> None:
    require(isinstance(n_shuffles, (int, np.integer)) and not isinstance(n_shuffles, bool)
            and n_shuffles >= 0, f"n_shuffles must be a non-negative integer, got {n_shuffles!r}")


def _row_labels(x: ArrayLike) -> NDArray[np.int64]:
    """One integer label per row (a row of several columns is one symbol)."""
    arr = np.asarray(x)
    require(arr.ndim >= 1 and arr.shape[0] > 0, "need at least one sample")
    if arr.ndim == 1:
        return as_labels(arr)
    _, inverse = np.unique(arr.reshape(arr.shape[0], -1), axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64)


def _baseline(shuffled: NDArray[np.float64]) -> tuple[float, float]:
    finite = shuffled[np.isfinite(shuffled)]
    if finite.size == 0:
        return math.nan, math.nan
    return float(finite.mean()), float(finite.std(ddof=1)) if finite.size > 1 else 0.0


def mutual_information(
    x: ArrayLike,
    y: ArrayLike,
    n_shuffles: int = 20,
    seed: int = 0,
    name: str = "mutual_information",
) -> MetricResult:
    """Plug-in mutual information of two paired discrete samples, with a permutation baseline.

    ``I = H(X) + H(Y) - H(X, Y)`` of the empirical distributions, in bits; rows of a 2-D
    array are one symbol each.  The plug-in estimate is biased upwards by about
    ``(K_X - 1)(K_Y - 1) / (2 N ln 2)`` bits for independent samples; the baseline (``x``
    permuted ``n_shuffles`` times) measures that bias.

    Parameters
    ----------
    x, y : array_like
        (N,) or (N, k) paired samples.
    n_shuffles : int, default 20
        Permutations for the baseline (0: none).
    seed : int, default 0
        Seed of the permutations.
    name : str
        The result's name.

    Returns
    -------
    MetricResult
        ``upper_bound`` is ``min(H(X), H(Y))``.
    """
    _check_shuffles(n_shuffles)
    xl, yl = _row_labels(x), _row_labels(y)
    require(xl.size == yl.size, f"x and y must have the same number of samples, "
                                f"got {xl.size} and {yl.size}")
    ny = int(yl.max()) + 1
    rng = np.random.default_rng(seed)
    shuffled = np.array([mi_from_labels(rng.permutation(xl), yl, ny) for _ in range(n_shuffles)],
                        dtype=np.float64)
    mean, std = _baseline(shuffled)
    hx, hy = entropy_bits(np.bincount(xl)), entropy_bits(np.bincount(yl))
    return MetricResult(name=name, value=mi_from_labels(xl, yl, ny), baseline_mean=mean,
                        baseline_std=std, n_samples=int(xl.size), upper_bound=min(hx, hy),
                        unit="bits", shuffled=shuffled,
                        detail={"entropy_x_bits": hx, "entropy_y_bits": hy})


def _max_message_entropy(samples: MessageSamples, vocab: int) -> float:
    positions = samples.messages.shape[1]
    return min(math.log2(samples.n), positions * math.log2(max(vocab, 1)))


def message_entropy(
    episodes: Episodes, agent: int | None = None, unit: str = "step"
) -> MetricResult:
    """Entropy of the heard messages, in bits (positive signalling's first check).

    A speaker that always says the same thing has entropy 0 and can signal nothing; high
    entropy alone does not show that the messages mean anything (a random speaker has the
    most).  ``upper_bound`` is ``min(log2 N, L log2 V)``; there is no baseline (permuting
    messages does not change their entropy).

    Parameters
    ----------
    episodes : Episodes
    agent : int, optional
        One sender (default: all, pooled).
    unit : {"step", "episode", "auto"}, default "step"
        What one message is (:func:`message_samples`).

    Returns
    -------
    MetricResult
    """
    samples = message_samples(episodes, agent, unit)
    labels = _row_labels(samples.messages)
    return MetricResult(name="message_entropy", value=entropy_bits(np.bincount(labels)) + 0.0,
                        baseline_mean=math.nan, baseline_std=math.nan, n_samples=samples.n,
                        upper_bound=_max_message_entropy(samples, episodes.vocab_size),
                        unit="bits", shuffled=np.zeros(0),
                        detail={"unit": samples.unit, "agent": agent})


def distinct_messages(
    episodes: Episodes, agent: int | None = None, unit: str = "step"
) -> MetricResult:
    """How many distinct messages the speakers use (``upper_bound``: ``min(N, V**L)``).

    Parameters
    ----------
    episodes : Episodes
    agent : int, optional
    unit : {"step", "episode", "auto"}, default "step"

    Returns
    -------
    MetricResult
        ``detail["counts"]`` maps each message (symbols joined by ``"."``) to its count,
        for the 20 most frequent.
    """
    samples = message_samples(episodes, agent, unit)
    words, counts = np.unique(samples.messages, axis=0, return_counts=True)
    order = np.argsort(-counts, kind="stable")[:20]
    top = {_word(words[i]): int(counts[i]) for i in order}
    bound = min(float(samples.n), float(episodes.vocab_size) ** samples.messages.shape[1])
    return MetricResult(name="distinct_messages", value=float(len(words)),
                        baseline_mean=math.nan, baseline_std=math.nan, n_samples=samples.n,
                        upper_bound=bound, unit="count", shuffled=np.zeros(0),
                        detail={"unit": samples.unit, "agent": agent, "counts": top})


def _word(row: NDArray) -> str:
    return ".".join("_" if v == PAD else str(int(v)) for v in row)


def speaker_consistency(
    episodes: Episodes, agent: int | None = None, n_shuffles: int = 20, seed: int = 0
) -> MetricResult:
    """Speaker consistency: MI between a speaker's message and its own action, in bits.

    Lowe et al. (2019): a speaker whose messages are consistent with what it then does
    signals positively.  One sample per heard message (episode, step, sender); the action
    is the sender's environment action at the step it sends the message.

    Parameters
    ----------
    episodes : Episodes
        A record with ``actions``.
    agent : int, optional
        One sender (default: all, pooled).
    n_shuffles : int, default 20
    seed : int, default 0

    Returns
    -------
    MetricResult
    """
    episodes.require_arrays("actions")
    samples = message_samples(episodes, agent, "step")
    result = mutual_information(samples.messages, samples.actions, n_shuffles, seed,
                                name="speaker_consistency")
    return _with_detail(result, agent=agent)


def _with_detail(result: MetricResult, **extra: Any) -> MetricResult:
    return MetricResult(**{**{k: getattr(result, k) for k in result.__dataclass_fields__},
                           "detail": {**result.detail, **extra}})


def signalling_information(
    episodes: Episodes,
    feature: str | Sequence[str],
    agent: int | None = None,
    unit: str = "step",
    n_shuffles: int = 20,
    seed: int = 0,
) -> MetricResult:
    """MI between a message and a feature of its sender (its private state), in bits.

    The generic form of :func:`protocolscope.analysis.message_state_information`: does
    the message say something about what its sender sees or is?  Several features are
    taken jointly (one symbol per combination).

    Parameters
    ----------
    episodes : Episodes
    feature : str or sequence of str
        Names in ``episodes.features``.
    agent : int, optional
    unit : {"step", "episode", "auto"}, default "step"
    n_shuffles : int, default 20
    seed : int, default 0

    Returns
    -------
    MetricResult
        ``upper_bound`` is ``min(H(message), H(feature))``.
    """
    names = feature_names(episodes, feature)
    samples = message_samples(episodes, agent, unit)
    target = _joint(samples, names)
    result = mutual_information(samples.messages, target, n_shuffles, seed,
                                name="signalling_information")
    return _with_detail(result, features=list(names), unit=samples.unit, agent=agent)


def feature_names(episodes: Episodes, feature: str | Sequence[str] | None) -> tuple[str, ...]:
    if feature is None:
        names = tuple(sorted(episodes.features))
    elif isinstance(feature, str):
        names = (feature,)
    else:
        names = tuple(feature)
    require(len(names) > 0, "these episodes have no features (Episodes.features is empty)")
    unknown = [n for n in names if n not in episodes.features]
    if unknown:
        require(False, f"unknown feature {unknown[0]!r}; these episodes have "
                       f"{', '.join(sorted(episodes.features)) or 'none'}")
    return names


def _joint(samples: MessageSamples, names: Sequence[str]) -> NDArray[np.int64]:
    columns = [samples.features[n].reshape(samples.n, -1) for n in names]
    return _row_labels(np.concatenate([_columns_as_labels(c) for c in columns], axis=1))


def _columns_as_labels(x: NDArray) -> NDArray[np.int64]:
    return np.stack([as_labels(x[:, j]) for j in range(x.shape[1])], axis=1)


def conditional_mutual_information(
    x: ArrayLike,
    y: ArrayLike,
    z: ArrayLike,
    n_shuffles: int = 20,
    seed: int = 0,
    name: str = "conditional_mutual_information",
) -> MetricResult:
    """Plug-in ``I(X; Y | Z)`` in bits, with a baseline that permutes ``x`` within each ``z``.

    ``I(X; Y | Z) = H(X, Z) + H(Y, Z) - H(X, Y, Z) - H(Z)``.  Permuting ``x`` among the
    samples that share a value of ``z`` keeps ``P(x | z)`` and destroys any dependence
    on ``y`` given ``z``.

    Parameters
    ----------
    x, y, z : array_like
        (N,) or (N, k) paired samples.
    n_shuffles : int, default 20
    seed : int, default 0
    name : str

    Returns
    -------
    MetricResult
        ``upper_bound`` is ``min(H(X | Z), H(Y | Z))``.
    """
    _check_shuffles(n_shuffles)
    xl, yl, zl = _row_labels(x), _row_labels(y), _row_labels(z)
    require(xl.size == yl.size == zl.size, "x, y and z must have the same number of samples")

    def h(*labels: NDArray[np.int64]) -> float:
        return entropy_bits(np.bincount(_row_labels(np.stack(labels, axis=1))))

    def cmi(xs: NDArray[np.int64]) -> float:
        return max(h(xs, zl) + h(yl, zl) - h(xs, yl, zl) - h(zl), 0.0)

    rng = np.random.default_rng(seed)
    order = np.argsort(zl, kind="stable")
    bounds = np.flatnonzero(np.diff(zl[order])) + 1

    def permuted() -> NDArray[np.int64]:
        out = xl.copy()
        for group in np.split(order, bounds):
            out[group] = xl[rng.permutation(group)]
        return out

    shuffled = np.array([cmi(permuted()) for _ in range(n_shuffles)], dtype=np.float64)
    mean, std = _baseline(shuffled)
    hz = h(zl)
    return MetricResult(name=name, value=cmi(xl), baseline_mean=mean, baseline_std=std,
                        n_samples=int(xl.size), upper_bound=min(h(xl, zl), h(yl, zl)) - hz,
                        unit="bits", shuffled=shuffled)


def listening_samples(
    episodes: Episodes,
    agent: int | None = None,
    listener: int | None = None,
    given: str | Sequence[str] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64] | None]:
    """Each heard message, its listener's action at the step it hears it and, with
    ``given``, the listener's features then: (messages (N, L), actions (N,), features
    (N, k) or None); one sample per listener."""
    episodes.require_arrays("received_from", "actions")
    check_agent(episodes, agent)
    check_agent(episodes, listener)
    names = None if given is None else feature_names(episodes, given)
    routing = np.asarray(episodes.received_from)
    hear = (routing >= 0) & np.asarray(episodes.alive, bool)[:, :, None]
    if agent is not None:
        hear &= routing == agent
    if listener is not None:
        keep = np.zeros(episodes.n_agents, dtype=bool)
        keep[listener] = True
        hear &= keep[None, None, :]
    require(bool(hear.any()), "these episodes hold no heard message"
            + ("" if agent is None else f" from agent {agent}")
            + ("" if listener is None else f" to agent {listener}"))
    e, t, r = np.nonzero(hear)
    sent = np.asarray(episodes.messages).astype(np.int64)[e, t - 1, routing[e, t, r]]
    acted = np.asarray(episodes.actions)[e, t, r].astype(np.int64)
    if names is None:
        return sent, acted, None
    feats = np.concatenate([_columns_as_labels(np.asarray(episodes.features[n])[e, t, r]
                                               .reshape(len(e), -1)) for n in names], axis=1)
    return sent, acted, feats


def instantaneous_coordination(
    episodes: Episodes,
    agent: int | None = None,
    listener: int | None = None,
    given: str | Sequence[str] | None = None,
    n_shuffles: int = 20,
    seed: int = 0,
) -> MetricResult:
    """Instantaneous coordination: MI between a message and its listener's next action.

    Lowe et al. (2019): a listener whose action at the step it hears a message depends on
    that message listens positively, observationally.  One sample per (heard message,
    listener): the message the sender sent at step ``t - 1`` and the action the listener
    takes at step ``t``.  A listener that combines the message with what it sees (acts on
    ``message xor colour``) can have an IC of 0 while relying on the message; ``given``
    conditions on the listener's own features, ``I(m; a | f)``, which shows it.  It is an
    observational measure; the interventional one (does the action change when the
    message is changed?) is the CIC of :func:`protocolscope.analysis.causal_influence`,
    which needs the network.

    Parameters
    ----------
    episodes : Episodes
        A record with ``received_from`` and ``actions``.
    agent, listener : int, optional
        Only this sender's messages, only this listener's actions (default: all).
    given : str or sequence of str, optional
        Condition on these features of the listener (:func:`conditional_mutual_information`).
    n_shuffles : int, default 20
    seed : int, default 0

    Returns
    -------
    MetricResult
    """
    sent, acted, feats = listening_samples(episodes, agent, listener, given)
    if feats is None:
        result = mutual_information(sent, acted, n_shuffles, seed,
                                    name="instantaneous_coordination")
    else:
        result = conditional_mutual_information(sent, acted, feats, n_shuffles, seed,
                                                name="instantaneous_coordination")
    names = None if given is None else list(feature_names(episodes, given))
    return _with_detail(result, agent=agent, listener=listener, given=names)


# ---------------------------------------------------------------------------------------------
# compositionality: array scores
# ---------------------------------------------------------------------------------------------


def _check_pair(meanings: ArrayLike, messages: ArrayLike) -> tuple[NDArray, NDArray]:
    m = np.asarray(meanings)
    s = np.asarray(messages)
    m = m.reshape(m.shape[0], -1) if m.ndim >= 1 else m
    s = s.reshape(s.shape[0], -1) if s.ndim >= 1 else s
    require(m.ndim == 2 and s.ndim == 2 and m.shape[0] == s.shape[0] and m.shape[0] >= 2,
            f"meanings and messages must be (N, K) and (N, L) with the same N >= 2, got "
            f"{np.shape(meanings)} and {np.shape(messages)}")
    return m, s


def edit_distances(a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.float64]:
    """Levenshtein distance between the rows ``a[i]`` and ``b[i]``, :data:`PAD` ignored.

    Vectorised over the pairs: one dynamic programme of ``L_a x L_b`` steps.
    """
    a, b = np.asarray(a), np.asarray(b)
    p, la = a.shape
    lb = b.shape[1]
    # drop the padding by shifting each row's symbols to the front; track true lengths
    len_a, len_b = (a != PAD).sum(axis=1), (b != PAD).sum(axis=1)
    a = np.take_along_axis(a, np.argsort(a == PAD, axis=1, kind="stable"), axis=1)
    b = np.take_along_axis(b, np.argsort(b == PAD, axis=1, kind="stable"), axis=1)
    prev = np.broadcast_to(np.arange(lb + 1, dtype=np.float64), (p, lb + 1)).copy()
    rows = [prev]
    for i in range(1, la + 1):
        cur = np.empty((p, lb + 1))
        cur[:, 0] = i
        for j in range(1, lb + 1):
            sub = prev[:, j - 1] + (a[:, i - 1] != b[:, j - 1])
            cur[:, j] = np.minimum(np.minimum(prev[:, j] + 1, cur[:, j - 1] + 1), sub)
        rows.append(cur)
        prev = cur
    table = np.stack(rows, axis=1)  # (P, la + 1, lb + 1)
    return table[np.arange(p), len_a, len_b]


def _distances(x: NDArray, metric: str | Callable) -> NDArray[np.float64]:
    if metric == "edit":
        i, j = np.triu_indices(x.shape[0], k=1)
        return edit_distances(x[i], x[j])
    return pdist(x.astype(np.float64), metric=metric)


def topsim_score(
    meanings: ArrayLike,
    messages: ArrayLike,
    meaning_metric: str | Callable = "hamming",
    message_metric: str | Callable = "hamming",
    unique: bool = True,
) -> float:
    """Topographic similarity: Spearman's rho between pairwise meaning and message distances.

    Brighton & Kirby (2006).  Over all pairs of samples ``i < j``, the rank correlation of
    ``d_meaning(i, j)`` and ``d_message(i, j)``; 1 when similar meanings always get similar
    messages (a compositional code with one position per attribute under Hamming
    distances), about 0 for an arbitrary mapping.  With ``unique`` (the default) each
    distinct (meaning, message) pair counts once: the same meaning sent the same way many
    times would otherwise add pairs at distance 0 in both spaces and push any
    deterministic code towards a positive rho.

    Parameters
    ----------
    meanings : array_like
        (N, K) attributes of each sample.
    messages : array_like
        (N, L) symbols of each message.
    meaning_metric, message_metric : str or callable, default "hamming"
        Any ``scipy.spatial.distance.pdist`` metric; ``"edit"`` (messages) is the
        Levenshtein distance, :data:`PAD` symbols ignored.
    unique : bool, default True
        Count each distinct (meaning, message) pair once.

    Returns
    -------
    float
        NaN when either distance is constant over the pairs (or fewer than two remain).
    """
    m, s = _check_pair(meanings, messages)
    if unique:
        rows = np.unique(np.concatenate([m.astype(np.float64), s.astype(np.float64)], axis=1),
                         axis=0)
        m, s = rows[:, : m.shape[1]], rows[:, m.shape[1]:].astype(np.int64)
        if len(m) < 2:
            return math.nan
    dm, ds = _distances(m, meaning_metric), _distances(s, message_metric)
    if np.ptp(dm) == 0 or np.ptp(ds) == 0:
        return math.nan
    return float(spearmanr(dm, ds)[0])


def _mi_columns(x: NDArray[np.int64], y: NDArray[np.int64]) -> float:
    return mi_from_labels(x, y, int(y.max()) + 1)


def _information_gap(meanings: NDArray, representation: NDArray) -> float:
    """Mean over the non-constant columns ``r`` of (I1 - I2) / H(r), I1 >= I2 the two largest
    MIs of ``r`` with an attribute (Chaabouni et al. 2020)."""
    attrs = _columns_as_labels(meanings)
    require(attrs.shape[1] >= 2, "disentanglement needs at least two attributes "
                                 f"(meaning columns), got {attrs.shape[1]}")
    gaps = []
    for j in range(representation.shape[1]):
        r = as_labels(representation[:, j])
        h = entropy_bits(np.bincount(r))
        if h <= 0:
            continue
        mis = sorted((_mi_columns(attrs[:, k], r) for k in range(attrs.shape[1])), reverse=True)
        gaps.append((mis[0] - mis[1]) / h)
    return float(np.mean(gaps)) if gaps else math.nan


def posdis_score(meanings: ArrayLike, messages: ArrayLike) -> float:
    """Positional disentanglement (Chaabouni et al. 2020).

    For each message position ``j`` whose symbol is not constant, the gap between the two
    attributes it informs most about, ``(I(s_j; a_1) - I(s_j; a_2)) / H(s_j)``; averaged
    over those positions.  1 when every position encodes one attribute and nothing of the
    others, 0 when each position mixes attributes (``s_j = a_1 + a_2 mod V``).

    Parameters
    ----------
    meanings : array_like
        (N, K) attributes, ``K >= 2``.
    messages : array_like
        (N, L) symbols.

    Returns
    -------
    float
        NaN when every position is constant.
    """
    m, s = _check_pair(meanings, messages)
    return _information_gap(m, s)


def symbol_counts(messages: ArrayLike, vocab_size: int | None = None) -> NDArray[np.int64]:
    """(N, V) how often each symbol ``0 .. V-1`` occurs in each message (:data:`PAD` ignored)."""
    s = np.asarray(messages).astype(np.int64)
    s = s.reshape(s.shape[0], -1)
    vocab = int(max(s.max() + 1, 1)) if vocab_size is None else int(vocab_size)
    counts = np.zeros((s.shape[0], vocab), dtype=np.int64)
    rows, cols = np.nonzero(s != PAD)
    np.add.at(counts, (rows, s[rows, cols]), 1)
    return counts


def bosdis_score(meanings: ArrayLike, messages: ArrayLike, vocab_size: int | None = None) -> float:
    """Bag-of-symbols disentanglement (Chaabouni et al. 2020).

    :func:`posdis_score`'s gap with the count of each vocabulary symbol in the message in
    place of the symbol at each position: 1 when each symbol's count depends on one
    attribute only (order does not matter), 0 when a symbol's count mixes attributes.

    Parameters
    ----------
    meanings : array_like
        (N, K) attributes, ``K >= 2``.
    messages : array_like
        (N, L) symbols.
    vocab_size : int, optional
        Symbols ``0 .. V-1`` (default: the largest seen + 1).

    Returns
    -------
    float
    """
    m, s = _check_pair(meanings, messages)
    return _information_gap(m, symbol_counts(s, vocab_size))


def context_independence_score(
    meanings: ArrayLike, messages: ArrayLike, positional: bool = False
) -> float:
    """Context independence (Bogin et al. 2018).

    Concepts ``c`` are (attribute, value) pairs of the meanings; symbols ``v`` are the
    vocabulary symbols of the messages (with ``positional=True``, (position, symbol)
    pairs).  From the samples, ``p(v | c)`` is the fraction of samples with ``c`` in their
    meaning that have ``v`` in their message, ``p(c | v)`` the fraction with ``v`` in the
    message that have ``c`` in the meaning.  Each concept's symbol is
    ``v_c = argmax_v p(c | v)`` and

        CI = mean_c p(v_c | c) p(c | v_c).

    1 when each concept has its own symbol, always used for it and for nothing else,
    whatever the other attributes (the context) are.

    Parameters
    ----------
    meanings : array_like
        (N, K) attributes.
    messages : array_like
        (N, L) symbols.
    positional : bool, default False
        Count a symbol at different positions as different symbols.

    Returns
    -------
    float
    """
    m, s = _check_pair(meanings, messages)
    attrs = _columns_as_labels(m)
    n, k = attrs.shape
    offsets = np.concatenate([[0], np.cumsum(attrs.max(axis=0) + 1)])
    concept_ids = attrs + offsets[:-1]  # (N, K) one id per (attribute, value)
    concepts = np.zeros((n, int(offsets[-1])), dtype=bool)
    concepts[np.arange(n)[:, None], concept_ids] = True
    s = s.astype(np.int64)
    if positional:
        width = int(s.max()) + 2
        ids = np.where(s == PAD, PAD, s + width * np.arange(s.shape[1]))
    else:
        ids = s
    valid = ids != PAD
    _, inverse = np.unique(ids[valid], return_inverse=True)
    symbol_ids = np.full(ids.shape, -1, dtype=np.int64)
    symbol_ids[valid] = inverse.reshape(-1)
    symbols = np.zeros((n, int(inverse.max()) + 1 if inverse.size else 0), dtype=bool)
    rows, cols = np.nonzero(valid)
    symbols[rows, symbol_ids[rows, cols]] = True
    joint = concepts.T.astype(np.int64) @ symbols.astype(np.int64)  # (C, V) co-occurrences
    n_c, n_v = concepts.sum(axis=0), symbols.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        p_c_given_v = np.where(n_v > 0, joint / np.maximum(n_v, 1), 0.0)
        p_v_given_c = joint / np.maximum(n_c, 1)[:, None]
    present = n_c > 0
    if symbols.shape[1] == 0 or not present.any():
        return math.nan
    # the symbol most specific to each concept; ties go to the one most used with it
    best = np.argmax(p_c_given_v + 1e-9 * p_v_given_c, axis=1)
    rows = np.arange(joint.shape[0])
    scores = p_v_given_c[rows, best] * p_c_given_v[rows, best]
    return float(scores[present].mean())


# ---------------------------------------------------------------------------------------------
# compositionality on episodes
# ---------------------------------------------------------------------------------------------


def _meanings(samples: MessageSamples, names: Sequence[str]) -> NDArray[np.int64]:
    return np.concatenate([_columns_as_labels(samples.features[n].reshape(samples.n, -1))
                           for n in names], axis=1)


def _subsample(n: int, max_samples: int | None, seed: int) -> NDArray[np.int64]:
    if max_samples is None or n <= max_samples:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, max_samples, replace=False))


def _score_with_baseline(
    name: str,
    score: Callable[[NDArray, NDArray], float],
    meanings: NDArray,
    messages: NDArray,
    n_shuffles: int,
    seed: int,
    detail: dict[str, Any],
) -> MetricResult:
    _check_shuffles(n_shuffles)
    rng = np.random.default_rng(seed)
    value = score(meanings, messages)
    shuffled = np.array([score(meanings, messages[rng.permutation(len(messages))])
                         for _ in range(n_shuffles)], dtype=np.float64)
    mean, std = _baseline(shuffled)
    return MetricResult(name=name, value=value, baseline_mean=mean, baseline_std=std,
                        n_samples=int(len(messages)), upper_bound=1.0, unit="score",
                        shuffled=shuffled, detail=detail)


def _composition_inputs(
    episodes: Episodes, features: str | Sequence[str] | None, agent: int | None, unit: str
) -> tuple[MessageSamples, NDArray[np.int64], dict[str, Any]]:
    names = feature_names(episodes, features)
    samples = message_samples(episodes, agent, unit)
    detail = {"features": list(names), "unit": samples.unit, "agent": agent}
    return samples, _meanings(samples, names), detail


def topographic_similarity(
    episodes: Episodes,
    features: str | Sequence[str] | None = None,
    agent: int | None = None,
    unit: str = "auto",
    meaning_metric: str | Callable = "hamming",
    message_metric: str | Callable = "hamming",
    max_samples: int | None = 1000,
    unique: bool = True,
    n_shuffles: int = 20,
    seed: int = 0,
) -> MetricResult:
    """Topographic similarity of the heard messages (:func:`topsim_score`), with a baseline.

    Parameters
    ----------
    episodes : Episodes
    features : str or sequence of str, optional
        The attributes of the meaning (default: every feature); a (k)-column feature gives
        k attributes.
    agent : int, optional
    unit : {"auto", "step", "episode"}, default "auto"
        :func:`resolve_unit`.
    meaning_metric, message_metric : str or callable, default "hamming"
    max_samples : int or None, default 1000
        At most this many samples (a seeded random subset): the pairs grow as N**2.
    unique : bool, default True
        Count each distinct (meaning, message) pair once (:func:`topsim_score`).
    n_shuffles : int, default 20
    seed : int, default 0

    Returns
    -------
    MetricResult
    """
    samples, meanings, detail = _composition_inputs(episodes, features, agent, unit)
    keep = _subsample(samples.n, max_samples, seed)

    def score(m: NDArray, s: NDArray) -> float:
        return topsim_score(m, s, meaning_metric, message_metric, unique)

    detail.update(meaning_metric=str(meaning_metric), message_metric=str(message_metric),
                  unique=unique)
    return _score_with_baseline("topographic_similarity", score, meanings[keep],
                                samples.messages[keep], n_shuffles, seed, detail)


def positional_disentanglement(
    episodes: Episodes,
    features: str | Sequence[str] | None = None,
    agent: int | None = None,
    unit: str = "auto",
    n_shuffles: int = 20,
    seed: int = 0,
) -> MetricResult:
    """Positional disentanglement of the heard messages (:func:`posdis_score`), with a baseline.

    Parameters are those of :func:`topographic_similarity`; at least two attributes.
    """
    samples, meanings, detail = _composition_inputs(episodes, features, agent, unit)
    return _score_with_baseline("positional_disentanglement", posdis_score, meanings,
                                samples.messages, n_shuffles, seed, detail)


def bag_of_symbols_disentanglement(
    episodes: Episodes,
    features: str | Sequence[str] | None = None,
    agent: int | None = None,
    unit: str = "auto",
    n_shuffles: int = 20,
    seed: int = 0,
) -> MetricResult:
    """Bag-of-symbols disentanglement of the heard messages (:func:`bosdis_score`).

    Parameters are those of :func:`topographic_similarity`; at least two attributes.
    """
    samples, meanings, detail = _composition_inputs(episodes, features, agent, unit)
    vocab = episodes.vocab_size

    def score(m: NDArray, s: NDArray) -> float:
        return bosdis_score(m, s, vocab)

    return _score_with_baseline("bag_of_symbols_disentanglement", score, meanings,
                                samples.messages, n_shuffles, seed, detail)


def context_independence(
    episodes: Episodes,
    features: str | Sequence[str] | None = None,
    agent: int | None = None,
    unit: str = "auto",
    positional: bool = False,
    n_shuffles: int = 20,
    seed: int = 0,
) -> MetricResult:
    """Context independence of the heard messages (:func:`context_independence_score`).

    Parameters are those of :func:`topographic_similarity`, plus ``positional``.
    """
    samples, meanings, detail = _composition_inputs(episodes, features, agent, unit)
    detail["positional"] = positional

    def score(m: NDArray, s: NDArray) -> float:
        return context_independence_score(m, s, positional)

    return _score_with_baseline("context_independence", score, meanings, samples.messages,
                                n_shuffles, seed, detail)


# ---------------------------------------------------------------------------------------------
# all of them
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProtocolMetrics(Readable):
    """Every metric that applies to a record (:func:`protocol_metrics`).

    Attributes
    ----------
    results : dict of str to MetricResult
        By name; signalling information has one entry per feature
        (``"signalling_information[digit]"``).
    skipped : dict of str to str
        The metrics that do not apply, and why.
    """

    results: dict[str, MetricResult]
    skipped: dict[str, str]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable values."""
        return {"results": {k: v.to_dict() for k, v in self.results.items()},
                "skipped": dict(self.skipped)}

    def as_table(self) -> tuple[list[str], list[list[Any]]]:
        """One row per metric, then one per skipped metric with the reason."""
        rows = [_row(name, r) for name, r in self.results.items()]
        rows += [[name, None, None, None, None, "", None, f"skipped: {why}"]
                 for name, why in self.skipped.items()]
        return TABLE_COLUMNS, rows


def _varying_features(samples: MessageSamples, names: Sequence[str]) -> list[str]:
    return [n for n in names
            if np.unique(samples.features[n].reshape(samples.n, -1), axis=0).shape[0] > 1]


# ---------------------------------------------------------------------------------------------
# the registry
# ---------------------------------------------------------------------------------------------


@dataclass
class MetricContext:
    """What a registered metric reads: the record, the sender, the features and the
    shuffle settings of one :func:`protocol_metrics` call, and its results so far."""

    episodes: Episodes
    agent: int | None
    features: list[str]
    n_shuffles: int
    seed: int
    results: dict[str, MetricResult] = field(default_factory=dict)

    @property
    def kw(self) -> dict[str, int]:
        return {"n_shuffles": self.n_shuffles, "seed": self.seed}


@dataclass(frozen=True)
class Metric:
    """One entry of :data:`METRICS`.

    Attributes
    ----------
    name : str
        What ``protocol_metrics(metrics=[...])`` and ``--track-metrics`` call it.
    needs : tuple of str
        Record fields it reads besides the messages: ``"actions"``,
        ``"received_from"``, ``"features"``; a record without one skips it with the reason.
    summary : str
        One line: what it measures.
    measure : callable
        ``measure(context) -> {key: MetricResult or str}``: its results by key (a metric
        may give several, ``signalling_information[digit]``), a string where one does
        not apply (the reason).
    """

    name: str
    needs: tuple[str, ...]
    summary: str
    measure: Callable[[MetricContext], dict[str, MetricResult | str]]


#: the metrics :func:`protocol_metrics` runs, in order, by name (:func:`register_metric`)
METRICS: dict[str, Metric] = {}


def register_metric(metric: Metric) -> Metric:
    """Add ``metric`` to :data:`METRICS` (after the built-in ones); a name is taken once."""
    require(isinstance(metric, Metric), f"register_metric takes a Metric, got {metric!r}")
    require(metric.name not in METRICS, f"a metric named {metric.name!r} is registered")
    METRICS[metric.name] = metric
    return metric


def metric_names() -> list[str]:
    """The registered metrics' names, in the order :func:`protocol_metrics` runs them."""
    return list(METRICS)


def _missing(ctx: MetricContext, needs: Sequence[str]) -> str | None:
    ep = ctx.episodes
    for need in needs:
        if need == "actions" and "actions" in ep.missing:
            return "the record has no actions"
        if need == "received_from" and ep.received_from is None:
            return "the record does not say who heard what"
        if need == "features" and not ctx.features:
            return "the record has no features"
    return None


def _m_entropy(ctx: MetricContext) -> dict[str, MetricResult | str]:
    return {"message_entropy": message_entropy(ctx.episodes, ctx.agent)}


def _m_distinct(ctx: MetricContext) -> dict[str, MetricResult | str]:
    return {"distinct_messages": distinct_messages(ctx.episodes, ctx.agent)}


def _m_consistency(ctx: MetricContext) -> dict[str, MetricResult | str]:
    if np.unique(message_samples(ctx.episodes, ctx.agent, "step").actions).size > 1:
        return {"speaker_consistency": speaker_consistency(ctx.episodes, ctx.agent, **ctx.kw)}
    return {"speaker_consistency": "the speakers take one action whenever they speak: "
                                   "nothing to be consistent with"}


def _m_coordination(ctx: MetricContext) -> dict[str, MetricResult | str]:
    out: dict[str, MetricResult | str] = {
        "instantaneous_coordination": instantaneous_coordination(ctx.episodes, ctx.agent,
                                                                 **ctx.kw)}
    observed = [n for n in ctx.features if n in ctx.episodes.observed_features]
    if observed:
        key = "instantaneous_coordination[given listener features]"
        _, _, seen = listening_samples(ctx.episodes, ctx.agent, given=observed)
        if np.unique(seen, axis=0).shape[0] > 1:
            out[key] = instantaneous_coordination(ctx.episodes, ctx.agent, given=observed,
                                                  **ctx.kw)
        else:
            out[key] = "the listeners' observed features do not vary"
    return out


def _m_signalling(ctx: MetricContext) -> dict[str, MetricResult | str]:
    feature_names(ctx.episodes, ctx.features)
    step = message_samples(ctx.episodes, ctx.agent, "step")
    out: dict[str, MetricResult | str] = {}
    for name in ctx.features:
        key = f"signalling_information[{name}]"
        if name in _varying_features(step, [name]):
            out[key] = signalling_information(ctx.episodes, name, ctx.agent, **ctx.kw)
        else:
            out[key] = f"feature {name!r} is constant"
    return out


def _m_compositionality(ctx: MetricContext) -> dict[str, MetricResult | str]:
    ep, agent, kw = ctx.episodes, ctx.agent, ctx.kw
    feature_names(ep, ctx.features)
    unit = resolve_unit(ep, "auto", agent)
    samples = message_samples(ep, agent, unit)
    varying = _varying_features(samples, ctx.features)
    n_attributes = sum(samples.features[n].reshape(samples.n, -1).shape[1] for n in varying)
    if samples.messages.shape[1] < 2:
        return {"compositionality": "one symbol per message: nothing to compose"}
    if not varying:
        return {"compositionality": "no feature varies over the messages"}
    out: dict[str, MetricResult | str] = {
        "topographic_similarity": topographic_similarity(ep, varying, agent, unit, **kw)}
    if n_attributes < 2:
        out["disentanglement"] = "one attribute: disentanglement needs two"
        return out
    out["positional_disentanglement"] = positional_disentanglement(ep, varying, agent, unit,
                                                                   **kw)
    out["bag_of_symbols_disentanglement"] = bag_of_symbols_disentanglement(
        ep, varying, agent, unit, **kw)
    out["context_independence"] = context_independence(ep, varying, agent, unit, **kw)
    return out


for _metric in (
    Metric("message_entropy", (), "bits of the heard messages", _m_entropy),
    Metric("distinct_messages", (), "how many different messages are heard", _m_distinct),
    Metric("speaker_consistency", ("actions",),
           "bits a speaker's message shares with its own action", _m_consistency),
    Metric("instantaneous_coordination", ("actions", "received_from"),
           "bits a listener's action shares with what it heard (also given its own "
           "observed features)", _m_coordination),
    Metric("signalling_information", ("features",),
           "bits the messages carry about each feature of their senders", _m_signalling),
    Metric("compositionality", ("features",),
           "topographic similarity, positional and bag-of-symbols disentanglement, "
           "context independence", _m_compositionality),
):
    register_metric(_metric)


#: what :func:`protocol_metrics` skips when no message is heard
SILENT_SKIPS = ("message_entropy", "distinct_messages", "speaker_consistency",
                "instantaneous_coordination", "signalling_information", "compositionality")


def protocol_metrics(
    episodes: Episodes,
    features: Sequence[str] | None = None,
    agent: int | None = None,
    n_shuffles: int = 20,
    seed: int = 0,
    metrics: Sequence[str] | None = None,
) -> ProtocolMetrics:
    """Every registered metric (:data:`METRICS`) that applies to ``episodes``, in order;
    ``metrics`` names the ones to run (default: all).  The built-in ones:

    * always: :func:`message_entropy` and :func:`distinct_messages` (per heard message);
    * with actions: :func:`speaker_consistency` (when the speakers' actions vary); with
      actions and ``received_from``:
      :func:`instantaneous_coordination`, and again given the listener's observed features
      (``Episodes.observed_features``);
    * one :func:`signalling_information` per feature that varies over the samples;
    * the four compositionality metrics when a message has more than one position
      (:func:`resolve_unit`) and the varying features give at least two attributes
      (topographic similarity needs only one).

    When no message is heard (every sender silent, or every episode over before one is
    heard) nothing applies: every entry of :data:`SILENT_SKIPS` is skipped with that reason.

    Parameters
    ----------
    episodes : Episodes
    features : sequence of str, optional
        The features to use (default: all).
    agent : int, optional
        One sender (default: all, pooled).
    n_shuffles : int, default 20
    seed : int, default 0
    metrics : sequence of str, optional
        Names in :data:`METRICS` (``protocolscope.analysis.metric_names()``).

    Returns
    -------
    ProtocolMetrics
    """
    require(metrics is None or (not isinstance(metrics, str)
                                and all(m in METRICS for m in metrics)),
            f"metrics must be names of {', '.join(METRICS)}, got {metrics!r}")
    wanted = list(METRICS) if metrics is None else list(metrics)
    check_agent(episodes, agent)
    if not heard_mask(episodes, agent, refuse_none=False).any():
        silent = "no message is heard in these episodes" + (
            "" if agent is None else f" from agent {agent}")  # an untrained or mute sender
        return ProtocolMetrics({}, {k: silent for k in SILENT_SKIPS
                                    if k in wanted or k not in METRICS})
    ctx = MetricContext(episodes, agent, list(features) if features is not None
                        else sorted(episodes.features), n_shuffles, seed)
    skipped: dict[str, str] = {}
    for name in wanted:
        metric = METRICS[name]
        why = _missing(ctx, metric.needs)
        if why is not None:
            key = "signalling_information" if name == "signalling_information" else name
            skipped[key] = why
            continue
        for key, found in metric.measure(ctx).items():
            if isinstance(found, str):
                skipped[key] = found
            else:
                ctx.results[key] = found
    return ProtocolMetrics(ctx.results, skipped)
