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

import dataclasses
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from torch import Tensor

from protocolscope.algorithms import get_channel as get_method
from protocolscope.algorithms import index_to_bits
from protocolscope.device import generator, network_on, on_device
from protocolscope.errors import require
from protocolscope.rollout import rollout

if TYPE_CHECKING:
    from protocolscope.checkpoint import Checkpoint
    from protocolscope.games.base import Game, GameBatch

#: the most message bits :func:`causal_influence` enumerates (2**8 = 256 counterfactuals)
MAX_BITS = 8
POLICIES = ("softmax", "greedy")
ABLATIONS = ("zero", "shuffle", "random")
#: the split and channel of every rollout in this module
SPLIT = "test"
_LN2 = math.log(2.0)
#: the ablation generator's stream is derived from ``seed`` with this tag, so that it never
#: replays the stream that drew the episodes (both would otherwise be seeded with ``seed``)
_ABLATION_STREAM = 0xAB1A7E


# ---------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    """NaN -> None and tuples -> lists, recursively: strict JSON has no NaN."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class CausalInfluence:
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
        :func:`protocolscope.evaluate` gives for ``n_episodes`` and ``seed``.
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
        return _plain(asdict(self))


@dataclass(frozen=True)
class MessageAblation:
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
        return _plain(asdict(self))


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def receiving_agents(game: Game, batch: GameBatch, t: int) -> Tensor:
    """(B, n) bool: which agents receive a message at step ``t``: those that hear some
    sender (:meth:`Game.heard`, the game's own description of its routing)."""
    return game.heard(batch, t).any(dim=-1)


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


def _repeat_batch(x: Tensor, copies: int) -> Tensor:
    """(B, ...) -> (copies * B, ...), copy-major."""
    return x.repeat(copies, *([1] * (x.dim() - 1)))


def _repeat_groups(x: Tensor, copies: int) -> Tensor:
    """(G, R, ...) -> (G, copies * R, ...), copy-major within each group.

    The C-Net's recurrent state and cached task embedding are (G, R, ...) with the episode
    outermost within each group (:meth:`CNet.to_groups`: R = B * n shared, R = B per agent),
    so this is the layout of a batch made by :func:`_repeat_batch`.
    """
    return x.repeat(1, copies, *([1] * (x.dim() - 2)))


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
    checkpoint: Checkpoint,
    n_episodes: int,
    seed: int,
    policies: tuple[tuple[str, float | None], ...],
) -> tuple[CausalInfluence, ...]:
    """One factual rollout, CIC for each ``(policy, temperature)``."""
    cfg, game, net = checkpoint.config, checkpoint.game, checkpoint.net
    bits = game.message_bits
    require(bits <= MAX_BITS,
            f"causal influence enumerates all 2**message_bits messages: message_bits must be "
            f"<= {MAX_BITS}, got {bits}")
    method = get_method(cfg.method, bits)
    k = 2**bits
    values = index_to_bits(torch.arange(k), bits)  # (K, bits)
    b, n, n_act, steps = n_episodes, game.n_agents, game.n_actions, game.n_steps
    cached_task = game.static_observation and game.obs_kind == "image"

    gen = generator(seed)
    batch = game.reset(b, gen, split=SPLIT)
    h = net.initial_state(b)
    prev_action = torch.full((b, n), n_act, dtype=torch.long)
    prev_message = method.initial_message_input(b, n)
    sent: Tensor | None = None
    task = task_cf = None
    total_reward = torch.zeros(b)
    sums = torch.zeros(len(policies), steps, dtype=torch.float64)
    counts = torch.zeros(steps, dtype=torch.long)
    for t in range(steps):
        alive = ~batch.done
        obs = game.observe(batch, t)
        incoming = game.receive(batch, t, sent)
        events = receiving_agents(game, batch, t) & alive.unsqueeze(1)  # (B, n)
        mask = game.action_mask(batch, t)
        if cached_task and t == 0:
            task = net.task_gates(obs)
            task_cf = _repeat_groups(task, k)
        # the counterfactuals: every receiver hears value v, the others what they heard;
        # rows are independent in eval mode, so all receivers are intervened on at once
        if events.any():
            heard = torch.where(events[None, :, :, None], values[:, None, None, :],
                                incoming.unsqueeze(0))  # (K, B, n, bits)
            q_cf, _, _ = net(
                _repeat_batch(obs, k),
                heard.reshape(k * b, n, bits),
                _repeat_batch(prev_action, k),
                tuple(_repeat_groups(x, k) for x in h),
                None if prev_message is None else _repeat_batch(prev_message, k),
                task_cf,
                step=t,
            )
            q_cf = q_cf.reshape(k, b, n, n_act)
            for i, (policy, temperature) in enumerate(policies):
                mi = _uniform_mutual_information(_log_policy(q_cf, mask, policy, temperature))
                sums[i, t] = mi[events].sum()
            counts[t] = events.sum()
        # the factual step, exactly as protocolscope.rollout plays it
        q, m_out, h = net(obs, incoming, prev_action, h, prev_message, task, step=t)
        actions = q.masked_fill(~mask, float("-inf")).argmax(dim=-1)
        out = method.greedy(m_out, cfg.threshold)
        sent, prev_message = out.channel, out.message_input
        reward, _ = game.step(batch, t, actions, sent)
        total_reward += reward
        prev_action = actions

    oracle = game.oracle_reward()
    mean_reward = float(total_reward.mean())
    n_events = int(counts.sum())
    per_step_events = tuple(int(c) for c in counts)
    results = []
    for i, (policy, temperature) in enumerate(policies):
        per_step = tuple(float(s) / c / _LN2 if c else math.nan
                         for s, c in zip(sums[i].tolist(), per_step_events, strict=True))
        cic = float(sums[i].sum()) / n_events / _LN2 if n_events else math.nan
        results.append(CausalInfluence(
            cic_bits=cic, per_step_bits=per_step, n_events=n_events,
            per_step_events=per_step_events, policy=policy, temperature=temperature,
            message_bits=bits, n_episodes=n_episodes, seed=seed, mean_reward=mean_reward,
            normalised_reward=mean_reward / oracle,
        ))
    return tuple(results)


def _in_eval_mode(checkpoint: Checkpoint, fn: Callable[[Checkpoint], Any],
                  device: str = "cpu") -> Any:
    """``fn(checkpoint)`` in eval mode without autograd, on ``device`` (there on a copy of
    the checkpoint whose network is moved: :mod:`protocolscope.device`)."""
    net, target = network_on(checkpoint.net, device)
    if net is not checkpoint.net:
        checkpoint = dataclasses.replace(checkpoint, net=net)
    net = checkpoint.net
    was_training = net.training
    net.eval()
    try:
        with torch.inference_mode(), on_device(target):
            return fn(checkpoint)
    finally:
        net.train(was_training)


def causal_influence(
    checkpoint: Checkpoint,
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
    (result,) = _in_eval_mode(checkpoint,
                              lambda c: _influence(c, n_episodes, seed, ((policy, temp),)), device)
    return result


# ---------------------------------------------------------------------------------------------
# message ablations
# ---------------------------------------------------------------------------------------------


class _ReceiverProbe:
    """A game, unchanged, that remembers who received at the latest :meth:`receive` call.

    :func:`protocolscope.rollout.rollout` calls ``receive`` and then ``channel_hook`` for the
    same step, so the hook can read :attr:`receivers`.
    """

    def __init__(self, game: Game) -> None:
        self._game = game
        self.receivers: Tensor | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._game, name)

    def receive(self, batch: GameBatch, t: int, sent: Tensor | None) -> Tensor:
        self.receivers = receiving_agents(self._game, batch, t)
        return self._game.receive(batch, t, sent)


def ablation_generator(seed: int) -> torch.Generator:
    """The generator of the shuffles and coin flips of :func:`message_ablation`.

    Derived from ``seed`` (numpy ``SeedSequence``), not seeded with ``seed`` itself: the
    episodes are drawn from ``manual_seed(seed)``, and replaying that stream would make the
    "random" messages copies of the episodes' own random state (in parity, of the bits).
    """
    state = np.random.SeedSequence([seed, _ABLATION_STREAM]).generate_state(2, dtype=np.uint32)
    return generator(int(state[0]) << 31 | int(state[1]) >> 1)


def _shuffle_within_receivers(incoming: Tensor, receivers: Tensor, gen: torch.Generator) -> Tensor:
    """Give each receiver the message another episode's same agent received this step.

    For each agent, a uniformly random permutation of the episodes in which it receives
    (all episodes in parity and the MNIST games; those where it is in the room in switch).
    Non-receivers keep what they got.
    """
    b, n, bits = incoming.shape
    keys = torch.where(receivers, torch.rand((b, n), generator=gen), 2.0)
    sources = keys.argsort(dim=0)  # receivers first, in random order
    slots = (~receivers).to(torch.uint8).argsort(dim=0, stable=True)  # receivers first, in order
    source_of = torch.empty_like(slots).scatter_(0, slots, sources)
    shuffled = incoming.gather(0, source_of.unsqueeze(-1).expand(b, n, bits))
    return torch.where(receivers.unsqueeze(-1), shuffled, incoming)


def _ablation_hook(mode: str, probe: _ReceiverProbe, seed: int) -> Callable[[int, Tensor], Tensor]:
    gen = ablation_generator(seed)

    def hook(t: int, incoming: Tensor) -> Tensor:
        if mode == "zero":
            return torch.zeros_like(incoming)
        receivers = probe.receivers
        assert receivers is not None  # rollout calls receive before the hook
        if mode == "shuffle":
            return _shuffle_within_receivers(incoming, receivers, gen)
        coins = torch.randint(0, 2, incoming.shape, generator=gen).to(incoming.dtype)
        return torch.where(receivers.unsqueeze(-1), coins, incoming)

    return hook


def _greedy_mean_reward(checkpoint: Checkpoint, n_episodes: int, seed: int,
                        mode: str | None) -> float:
    cfg = checkpoint.config
    game: Any = checkpoint.game
    hook = None
    if mode is not None:
        game = _ReceiverProbe(checkpoint.game)
        hook = _ablation_hook(mode, game, seed)
    trace = rollout(checkpoint.net, game, n_episodes, generator(seed),
                    method=cfg.method, dru=cfg.make_dru("discrete"), epsilon=0.0,
                    noisy_channel=False, split=SPLIT, channel_hook=hook)
    return float(trace.episode_reward.mean())


def _ablation(checkpoint: Checkpoint, mode: str, n_episodes: int, seed: int,
              intact: float) -> MessageAblation:
    ablated = _greedy_mean_reward(checkpoint, n_episodes, seed, mode)
    oracle = checkpoint.game.oracle_reward()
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
    checkpoint: Checkpoint,
    mode: Literal["shuffle", "zero", "random"] = "shuffle",
    n_episodes: int = 1000,
    seed: int = 0,
    device: str = "cpu",
) -> MessageAblation:
    """Greedy reward with the channel intact and with it intervened on.

    Both rollouts play the same ``n_episodes`` held-out episodes (greedy, discrete channel)
    through :func:`protocolscope.rollout.rollout`; the ablated one replaces what the agents
    receive through its ``channel_hook``:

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

    def run(c: Checkpoint) -> MessageAblation:
        intact = _greedy_mean_reward(c, n_episodes, seed, None)
        return _ablation(c, mode, n_episodes, seed, intact)

    return _in_eval_mode(checkpoint, run, device)


# ---------------------------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------------------------


def communication_report(
    checkpoint: Checkpoint, n_episodes: int = 1000, seed: int = 0, device: str = "cpu"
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
    cfg = checkpoint.config

    def run(c: Checkpoint) -> dict[str, Any]:
        soft, greedy = _influence(c, n_episodes, seed, (("softmax", 1.0), ("greedy", None)))
        intact = _greedy_mean_reward(c, n_episodes, seed, None)
        ablations = {m: _ablation(c, m, n_episodes, seed, intact).to_dict() for m in ABLATIONS}
        oracle = checkpoint.game.oracle_reward()
        return {
            "checkpoint": str(checkpoint.path),
            "game": cfg.game,
            "method": cfg.method,
            "epoch": int(checkpoint.epoch),
            "n_episodes": n_episodes,
            "seed": seed,
            "split": SPLIT,
            "intact": {"mean_reward": intact, "normalised_reward": intact / oracle,
                       "oracle_reward": oracle},
            "cic": soft.to_dict(),
            "cic_greedy": greedy.to_dict(),
            "ablations": ablations,
        }

    return _plain(_in_eval_mode(checkpoint, run, device))
