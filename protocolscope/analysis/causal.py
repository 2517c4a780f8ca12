"""Interventions on the channel: do the messages change what the listeners do?

Statistics computed from recorded episodes (the mutual information between messages and
actions, for instance) can be high while the messages change nothing: a listener whose action
merely correlates with a message, through the state both depend on, looks the same as one
that acts on it (Lowe et al. 2019, "On the pitfalls of measuring emergent communication").
The metrics here need the checkpoint, because they intervene and run the network again:

* :func:`causal_influence` is the causal influence of communication (CIC): at every step at
  which an agent receives a message, its received message is replaced by each of the
  ``2**bits`` possible values from the same recurrent state, and the mutual information
  between that intervened (uniform) message and the agent's action distribution is measured;
* :func:`message_ablation` is the reward of greedy play when the channel is cut (``"zero"``),
  scrambled across episodes (``"shuffle"``) or replaced by coin flips (``"random"``);
* :func:`communication_report` puts both into one JSON-serialisable dict.

Every rollout here is decentralised execution: greedy actions (epsilon 0), the discrete
channel (DIAL messages thresholded), the held-out split, batch norm in eval mode and no
gradients.  See ``docs/causal.md`` for the definitions and for why they are what they are.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import Tensor

from protocolscope.analysis.readable import Readable, plain
from protocolscope.errors import require
from protocolscope.execution.play import play, receiving_agents
from protocolscope.execution.policy import Intervention, Policy, as_policy, intervention_generator

if TYPE_CHECKING:
    from protocolscope.execution.policy import PolicySource

#: the generator of the ablations' shuffles and coin flips (the intervention's)
ablation_generator = intervention_generator
#: what an ablation mode does to what the receivers hear
_INTERVENTION_OF = {"zero": "zero", "shuffle": "permute", "random": "random"}

__all__ = ["ABLATIONS", "MAX_BITS", "CausalInfluence", "FormedFraction", "MessageAblation",
           "ProtocolFormed", "ablation_generator", "causal_influence", "communication_report",
           "formed_fraction", "message_ablation", "protocol_formed", "receiving_agents"]

#: the most message bits :func:`causal_influence` enumerates (2**8 = 256 counterfactuals)
MAX_BITS = 8
POLICIES = ("softmax", "greedy")
ABLATIONS = ("zero", "shuffle", "random")
#: the split and channel of every rollout in this module
SPLIT = "test"
_LN2 = math.log(2.0)


# ---------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CausalInfluence(Readable):
    """The causal influence of communication of a checkpoint (see :func:`causal_influence`).

    Attributes
    ----------
    cic_bits : float
        Mean CIC, in bits, over all receiving events (episode, step, agent); NaN if there
        was no event.  At most ``min(message_bits, log2(legal actions))``.
    per_step_bits : tuple of float
        Mean CIC of the events at each step (NaN at steps where nobody receives).
    n_events : int
        Number of receiving events averaged over.
    per_step_events : tuple of int
        Number of events at each step.
    policy : str
        ``"softmax"`` or ``"greedy"``: how the listener's action distribution was formed.
    temperature : float or None
        Softmax temperature (``None`` for greedy).
    message_bits : int
        Bits per message; ``2**message_bits`` counterfactual messages were tried per event.
    n_episodes, seed : int
        The episodes rolled out (held-out split).
    mean_reward, normalised_reward : float
        Reward of the factual (not intervened) greedy rollout: the same numbers as
        :func:`protocolscope.execution.evaluate` gives for ``n_episodes`` and ``seed``.
    """

    cic_bits: float
    per_step_bits: tuple[float, ...]
    n_events: int
    per_step_events: tuple[int, ...]
    policy: str
    temperature: float | None
    message_bits: int
    n_episodes: int
    seed: int
    mean_reward: float
    normalised_reward: float

    @property
    def cic_nats(self) -> float:
        """:attr:`cic_bits` in nats."""
        return self.cic_bits * _LN2

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable values (NaN becomes ``None``)."""
        return plain(asdict(self))


@dataclass(frozen=True)
class MessageAblation(Readable):
    """Greedy reward with the channel intact and intervened (see :func:`message_ablation`).

    Attributes
    ----------
    mode : str
        ``"zero"``, ``"shuffle"`` or ``"random"``.
    intact_mean_reward, ablated_mean_reward : float
        Mean episode reward without and with the intervention, on the same episodes.
    intact_normalised, ablated_normalised : float
        The same divided by the game's oracle reward.
    drop : float
        ``intact_normalised - ablated_normalised``: positive when the listeners rely on
        what they hear; 0 exactly for listeners that ignore their messages.
    oracle_reward : float
        The game's oracle reward.
    n_episodes, seed : int
        The episodes rolled out (held-out split).
    """

    mode: str
    intact_mean_reward: float
    ablated_mean_reward: float
    intact_normalised: float
    ablated_normalised: float
    drop: float
    oracle_reward: float
    n_episodes: int
    seed: int

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable values."""
        return plain(asdict(self))


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def _check_common(n_episodes: int, seed: int) -> None:
    require(isinstance(n_episodes, int) and not isinstance(n_episodes, bool) and n_episodes > 0,
            f"n_episodes must be a positive integer, got {n_episodes!r}")
    require(isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0,
            f"seed must be a non-negative integer, got {seed!r}")


def _check_policy(policy: str, temperature: float) -> float | None:
    require(policy in POLICIES,
            f"policy must be one of {', '.join(map(repr, POLICIES))}, got {policy!r}")
    if policy == "greedy":
        return None
    require(isinstance(temperature, (int, float)) and not isinstance(temperature, bool)
            and math.isfinite(temperature) and temperature > 0,
            f"temperature must be a finite number > 0, got {temperature!r}")
    return float(temperature)


def _log_policy(q: Tensor, mask: Tensor, policy: str, temperature: float | None) -> Tensor:
    """log pi(u) over legal actions, float64; ``-inf`` for illegal (or, greedy, unchosen) ones."""
    q = q.double().masked_fill(~mask, float("-inf"))
    if policy == "softmax":
        return torch.log_softmax(q / temperature, dim=-1)
    # the first maximal legal action, as the rollout's argmax picks it
    chosen = torch.nn.functional.one_hot(q.argmax(dim=-1), q.shape[-1]).bool()
    return torch.zeros_like(q).masked_fill(~chosen, float("-inf"))


def _uniform_mutual_information(log_p: Tensor) -> Tensor:
    """I(V; U) in nats for V uniform over the first dimension: (K, ..., A) -> (...).

    ``sum_v (1/K) KL(pi(.|v) || (1/K) sum_v' pi(.|v'))``.  It is exactly 0 where the
    distributions do not depend on ``v`` (bit for bit), and never negative.
    """
    p = log_p.exp()
    log_mean = p.mean(dim=0).log()
    terms = torch.where(p > 0, p * (log_p - log_mean), torch.zeros_like(p))
    mi = terms.sum(dim=-1).mean(dim=0).clamp_min(0.0)
    constant = (log_p == log_p[:1]).all(dim=0).all(dim=-1)
    return torch.where(constant, torch.zeros_like(mi), mi)


# ---------------------------------------------------------------------------------------------
# causal influence of communication
# ---------------------------------------------------------------------------------------------


def _influence(
    policy: Policy,
    n_episodes: int,
    seed: int,
    policies: tuple[tuple[str, float | None], ...],
) -> tuple[CausalInfluence, ...]:
    """One factual play, CIC for each ``(policy, temperature)``."""
    game = policy.game
    bits, steps = game.message_bits, game.n_steps
    require(bits <= MAX_BITS,
            f"causal influence enumerates all 2**message_bits messages: message_bits must be "
            f"<= {MAX_BITS}, got {bits}")
    sums = torch.zeros(len(policies), steps, dtype=torch.float64)
    counts = torch.zeros(steps, dtype=torch.long)

    def at_step(t: int, scores: Tensor, mask: Tensor, events: Tensor) -> None:
        # rows are independent in eval mode, so all receivers were intervened on at once
        for i, (name, temperature) in enumerate(policies):
            mi = _uniform_mutual_information(_log_policy(scores, mask, name, temperature))
            sums[i, t] = mi[events].sum()
        counts[t] = events.sum()

    trace = play(policy, n_episodes, seed, split=SPLIT, branch=at_step)
    oracle = game.oracle_reward()
    # each episode's reward summed step by step (float32), as the CIC has always reported
    # it; ``trace.episode_reward`` sums in another order, which moves the last digit where
    # rewards are not integers (MPE)
    total = torch.zeros_like(trace.rewards[0])
    for reward in trace.rewards:
        total += reward
    mean_reward = float(total.mean())
    n_events = int(counts.sum())
    per_step_events = tuple(int(c) for c in counts)
    results = []
    for i, (name, temperature) in enumerate(policies):
        per_step = tuple(float(s) / c / _LN2 if c else math.nan
                         for s, c in zip(sums[i].tolist(), per_step_events, strict=True))
        cic = float(sums[i].sum()) / n_events / _LN2 if n_events else math.nan
        results.append(CausalInfluence(
            cic_bits=cic, per_step_bits=per_step, n_events=n_events,
            per_step_events=per_step_events, policy=name, temperature=temperature,
            message_bits=bits, n_episodes=n_episodes, seed=seed, mean_reward=mean_reward,
            normalised_reward=mean_reward / oracle,
        ))
    return tuple(results)


def _policy_on(source: PolicySource, device: str) -> Policy:
    """The policy of ``source`` with its actor on ``device``."""
    return as_policy(source).on(device)


def causal_influence(
    checkpoint: PolicySource,
    n_episodes: int = 1000,
    seed: int = 0,
    policy: Literal["softmax", "greedy"] = "softmax",
    temperature: float = 1.0,
    device: str = "cpu",
) -> CausalInfluence:
    """Causal influence of communication (CIC) of a checkpoint's listeners.

    The checkpoint's policy is rolled out greedily (epsilon 0, discrete channel, held-out
    split).  At every step ``t``, for every agent that receives a message at ``t`` in an
    episode still running (:func:`receiving_agents`), its received message is replaced by
    each ``v`` in ``{0, 1}^bits`` and the network is run one step from the same recurrent
    state.  With ``pi(u | v)`` the agent's resulting distribution over its legal actions::

        CIC = sum_v p(v) KL( pi(. | v) || sum_v' p(v') pi(. | v') ),   p(v) = 2**-bits,

    which is the mutual information ``I(V; U)`` between a uniformly random intervened message
    and the action.  It is 0 exactly for a listener that ignores what it receives (NoComm,
    for one) and at most ``min(bits, log2(legal actions))``.  The result is the mean over all
    receiving (episode, step, agent) events, and per step.  The trajectory stays factual:
    interventions never feed into later steps.

    All ``2**bits`` counterfactuals of all episodes go through the network in one call per
    step (``2**bits * n_episodes`` rows; memory grows accordingly).

    Parameters
    ----------
    checkpoint : Checkpoint
        A loaded checkpoint (:func:`protocolscope.load_checkpoint` or ``train(...).checkpoint``).
    n_episodes : int, default 1000
        Episodes to roll out.
    seed : int, default 0
        Seed of the episodes: the same episodes as ``evaluate(checkpoint, n_episodes, seed)``.
    policy : {"softmax", "greedy"}, default "softmax"
        ``"softmax"``: ``pi(u | v) = softmax(Q(u | v) / temperature)`` over the legal actions;
        ``"greedy"``: the one-hot distribution on the greedy legal action, the policy that is
        actually executed (see ``docs/causal.md`` for the difference).
    temperature : float, default 1.0
        Softmax temperature, in reward units (ignored for ``"greedy"``).
    device : str, default "cpu"
        Where the rollouts run (``"cuda"``: on a copy of the network there).

    Returns
    -------
    CausalInfluence
        CIC in bits, per step, the event counts and the factual rollout's reward.

    Raises
    ------
    ProtocolscopeError
        For a bad argument, or a game with more than 8 message bits.
    """
    _check_common(n_episodes, seed)
    temp = _check_policy(policy, temperature)
    (result,) = _influence(_policy_on(checkpoint, device), n_episodes, seed, ((policy, temp),))
    return result


# ---------------------------------------------------------------------------------------------
# message ablations
# ---------------------------------------------------------------------------------------------


def _greedy_mean_reward(policy: Policy, n_episodes: int, seed: int, mode: str | None) -> float:
    intervene = None if mode is None else Intervention(_INTERVENTION_OF[mode], seed=seed)
    trace = play(policy, n_episodes, seed, split=SPLIT, intervene=intervene)
    return float(trace.episode_reward.mean())


def _ablation(policy: Policy, mode: str, n_episodes: int, seed: int,
              intact: float) -> MessageAblation:
    ablated = _greedy_mean_reward(policy, n_episodes, seed, mode)
    oracle = policy.game.oracle_reward()
    return MessageAblation(
        mode=mode, intact_mean_reward=intact, ablated_mean_reward=ablated,
        intact_normalised=intact / oracle, ablated_normalised=ablated / oracle,
        drop=(intact - ablated) / oracle, oracle_reward=oracle, n_episodes=n_episodes,
        seed=seed,
    )


def _check_mode(mode: str) -> None:
    require(mode in ABLATIONS,
            f"mode must be one of {', '.join(map(repr, ABLATIONS))}, got {mode!r}")


def message_ablation(
    checkpoint: PolicySource,
    mode: Literal["shuffle", "zero", "random"] = "shuffle",
    n_episodes: int = 1000,
    seed: int = 0,
    device: str = "cpu",
) -> MessageAblation:
    """Greedy reward with the channel intact and with it intervened on.

    Both rollouts play the same ``n_episodes`` held-out episodes (greedy, discrete channel)
    through :func:`protocolscope.algorithms.rollout.rollout`; the ablated one replaces what
    the agents receive through its ``channel_hook``:

    * ``"zero"``: every incoming message is all zeros (the channel is cut);
    * ``"shuffle"``: each receiver hears what the same agent heard at the same step in
      another episode: per step and agent, a random permutation of the episodes in which it
      receives (a message keeps its marginal distribution but loses its link to the episode);
    * ``"random"``: uniform random bits wherever a message is received; the others keep what
      they got (zeros, e.g. switch agents outside the room).

    Shuffles and coin flips come from :func:`ablation_generator` ``(seed)``.  A listener that
    ignores its messages loses nothing (the two rewards are equal exactly); one that relies
    on them drops (``ablated < intact``).

    Parameters
    ----------
    checkpoint : Checkpoint
        A loaded checkpoint.
    mode : {"shuffle", "zero", "random"}, default "shuffle"
        The intervention.
    n_episodes : int, default 1000
        Episodes to roll out.
    seed : int, default 0
        Seed of the episodes and of the intervention.
    device : str, default "cpu"
        Where the rollouts run (``"cuda"``: on a copy of the network there).

    Returns
    -------
    MessageAblation
        Intact and ablated mean and normalised rewards and the drop.
    """
    _check_mode(mode)
    _check_common(n_episodes, seed)
    policy = _policy_on(checkpoint, device)
    intact = _greedy_mean_reward(policy, n_episodes, seed, None)
    return _ablation(policy, mode, n_episodes, seed, intact)


# ---------------------------------------------------------------------------------------------
# has a protocol formed?
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProtocolFormed(Readable):
    """Whether a run's messages matter to what its receivers do (:func:`protocol_formed`).

    Attributes
    ----------
    formed : bool
        The shuffle ablation's drop is positive and significant: the one-sided paired
        t-test of the per-episode rewards, intact against shuffled, has ``p < alpha``.
    drop : float
        Normalised intact minus shuffled reward, on the same episodes.
    p_value, alpha : float
        The test's p-value (1 when no episode's reward moved) and its level.
    n_episodes, seed : int
        The held-out episodes played (as :func:`message_ablation`).
    """

    formed: bool
    drop: float
    p_value: float
    alpha: float
    n_episodes: int
    seed: int


def shuffle_test(intact: ArrayLike, shuffled: ArrayLike, oracle: float,
                 alpha: float = 0.01) -> tuple[bool, float, float]:
    """``(formed, drop, p_value)`` of per-episode rewards with and without the messages
    moved to other episodes (the same episodes, in the same order): ``drop`` is the mean
    of ``intact - shuffled`` over ``oracle``, ``p_value`` a one-sided paired t-test
    (``scipy.stats.ttest_rel``, ``alternative="greater"``; 1 when no reward moved), and
    ``formed`` is ``drop > 0 and p_value < alpha``.  What :func:`protocol_formed` decides
    with, for rewards played anywhere."""
    from scipy.stats import ttest_rel

    a = np.asarray(intact, dtype=np.float64)
    b = np.asarray(shuffled, dtype=np.float64)
    require(a.ndim == 1 and a.shape == b.shape and a.size > 1,
            f"intact and shuffled must be two 1-d arrays of one length > 1, got shapes "
            f"{a.shape} and {b.shape}")
    require(0 < alpha < 1, f"alpha must be in (0, 1), got {alpha!r}")
    p = float(ttest_rel(a, b, alternative="greater").pvalue) if (a != b).any() else 1.0
    drop = float((a - b).mean()) / oracle
    return bool(drop > 0 and p < alpha), drop, p


def protocol_formed(checkpoint: PolicySource, n_episodes: int = 1000, seed: int = 0,
                    alpha: float = 0.01, device: str = "cpu") -> ProtocolFormed:
    """Has ``checkpoint``'s protocol formed?  Its messages matter when its receivers do
    worse with each message moved to another episode (the ``"shuffle"`` ablation of
    :func:`message_ablation`, same episodes, same shuffles) than with their own: a
    one-sided paired t-test of the per-episode rewards (``scipy.stats.ttest_rel``,
    ``alternative="greater"``) at level ``alpha`` (:func:`shuffle_test`)."""
    _check_common(n_episodes, seed)
    require(0 < alpha < 1, f"alpha must be in (0, 1), got {alpha!r}")
    policy = _policy_on(checkpoint, device)
    intact = play(policy, n_episodes, seed, split=SPLIT).episode_reward.double()
    shuffled = play(policy, n_episodes, seed, split=SPLIT,
                    intervene=Intervention("permute", seed=seed)).episode_reward.double()
    formed, drop, p = shuffle_test(intact.numpy(), shuffled.numpy(),
                                   policy.game.oracle_reward(), alpha)
    return ProtocolFormed(formed=formed, drop=drop, p_value=p,
                          alpha=alpha, n_episodes=n_episodes, seed=seed)


@dataclass(frozen=True)
class FormedFraction(Readable):
    """In how many runs a protocol formed (:func:`formed_fraction`): each run's test."""

    names: tuple[str, ...]
    runs: tuple[ProtocolFormed, ...]

    @property
    def n_formed(self) -> int:
        return sum(r.formed for r in self.runs)

    @property
    def fraction(self) -> float:
        return self.n_formed / len(self.runs)

    def as_table(self) -> tuple[list[str], list[list[Any]]]:
        return (["run", "formed", "shuffle drop", "p"],
                [[n, r.formed, r.drop, r.p_value] for n, r in
                 zip(self.names, self.runs, strict=True)])

    def _title(self) -> str:
        alpha = self.runs[0].alpha if self.runs else float("nan")
        return (f"{self.n_formed} of {len(self.runs)} runs formed a protocol (shuffle drop > 0, "
                f"one-sided paired t-test p < {alpha:g})")

    def to_dict(self) -> dict[str, Any]:
        return plain({"n_formed": self.n_formed, "n_runs": len(self.runs),
                      "fraction": self.fraction,
                      "runs": {n: r.to_dict() for n, r in zip(self.names, self.runs,
                                                              strict=True)}})


def formed_fraction(sources: Any, names: Any = None, n_episodes: int = 1000, seed: int = 0,
                    alpha: float = 0.01) -> FormedFraction:
    """:func:`protocol_formed` of each of ``sources`` (checkpoints or policies)."""
    sources = list(sources)
    require(sources, "formed_fraction needs at least one run")
    names = tuple(names) if names is not None else tuple(f"run{k}" for k in range(len(sources)))
    require(len(names) == len(sources), "one name per run")
    return FormedFraction(names=names, runs=tuple(
        protocol_formed(s, n_episodes=n_episodes, seed=seed, alpha=alpha) for s in sources))


# ---------------------------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------------------------


def communication_report(
    checkpoint: PolicySource, n_episodes: int = 1000, seed: int = 0, device: str = "cpu"
) -> dict[str, Any]:
    """CIC (softmax at temperature 1, and greedy) and the three ablations, as a plain dict.

    Every value is a str, int, float, bool, None, list or dict (``json.dumps`` works on it;
    NaN is written as ``None``).  Keys: ``checkpoint``, ``game``, ``method``, ``epoch``,
    ``n_episodes``, ``seed``, ``split``, ``intact`` (mean and normalised reward of greedy
    play), ``cic`` and ``cic_greedy`` (:meth:`CausalInfluence.to_dict`) and ``ablations``
    (``{"zero": ..., "shuffle": ..., "random": ...}``, :meth:`MessageAblation.to_dict`).

    Parameters
    ----------
    checkpoint : Checkpoint
        A loaded checkpoint.
    n_episodes : int, default 1000
        Episodes per rollout.
    seed : int, default 0
        Seed of the episodes (the same episodes in every part of the report).
    device : str, default "cpu"
        Where the rollouts run (``"cuda"``: on a copy of the network there).

    Returns
    -------
    dict
        The report.
    """
    _check_common(n_episodes, seed)
    policy = _policy_on(checkpoint, device)
    soft, greedy = _influence(policy, n_episodes, seed, (("softmax", 1.0), ("greedy", None)))
    intact = _greedy_mean_reward(policy, n_episodes, seed, None)
    ablations = {m: _ablation(policy, m, n_episodes, seed, intact).to_dict() for m in ABLATIONS}
    oracle = policy.game.oracle_reward()
    meta = policy.meta
    return plain({
        "checkpoint": str(meta.get("checkpoint", policy.name)),
        "game": meta.get("game", getattr(policy.game, "name", "")),
        "method": policy.method,
        "epoch": int(meta.get("epoch", 0)),
        "n_episodes": n_episodes,
        "seed": seed,
        "split": SPLIT,
        "intact": {"mean_reward": intact, "normalised_reward": intact / oracle,
                   "oracle_reward": oracle},
        "cic": soft.to_dict(),
        "cic_greedy": greedy.to_dict(),
        "ablations": ablations,
    })
