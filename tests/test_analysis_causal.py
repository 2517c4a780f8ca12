"""Intervention metrics: causal influence of communication and message ablations."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor

from protocolscope import Checkpoint, TrainConfig, evaluate, make_game, train
from protocolscope.algorithms import get_channel, index_to_bits
from protocolscope.algorithms.rollout import rollout
from protocolscope.analysis import (
    CausalInfluence,
    MessageAblation,
    causal_influence,
    communication_report,
    message_ablation,
)
from protocolscope.analysis.causal import ablation_generator, receiving_agents
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.play import _ReceiverProbe
from protocolscope.execution.policy import Intervention
from protocolscope.execution.policy import _permute_within as _shuffle_within_receivers
from protocolscope.model.dru import DRU
from protocolscope.model.network import build_network

# --- scripted networks and checkpoints ----------------------------------------------------------


class ScriptedParity(torch.nn.Module):
    """Parity agents with the C-Net call signature.

    Agent 1 sends its bit (DIAL message +1 / -1).  A copying listener plays
    ``s2 xor heard``, whose Q exceeds the other action's by ``gap``; a deaf one plays ``s2``
    whatever it hears.
    """

    def __init__(self, listens: bool, gap: float = 3.0) -> None:
        super().__init__()
        self.listens, self.gap = listens, gap

    def initial_state(self, batch_size: int) -> tuple[Tensor, Tensor]:
        zeros = torch.zeros(1, batch_size * 2, 1)
        return (zeros, zeros)

    def forward(self, obs: Tensor, incoming: Tensor, prev_action: Tensor,
                h: tuple[Tensor, Tensor], prev_message: Tensor | None = None,
                task_embedding: Tensor | None = None,
                step: int = 0) -> tuple[Tensor, Tensor, tuple]:
        heard = incoming[..., 0].round().long() if self.listens else torch.zeros_like(obs)
        best = obs ^ heard
        q = self.gap * torch.nn.functional.one_hot(best, 2).float()
        message = (2.0 * obs - 1.0).unsqueeze(-1)
        return q, message, h


def scripted_checkpoint(listens: bool, gap: float = 3.0) -> Checkpoint:
    config = TrainConfig(game="parity", method="dial", hidden=16)
    return Checkpoint(path=Path("<scripted>"), config=config, game=make_game("parity"),
                      net=ScriptedParity(listens, gap), epoch=0)


def random_checkpoint(seed: int = 0, loud: bool = False, **options) -> Checkpoint:
    """An untrained C-Net: its listeners react to messages in some arbitrary way.

    ``loud`` scales the message input and the Q output up, so that what a listener hears
    moves its Q-values by O(1), far above float32 rounding.
    """
    config = TrainConfig(hidden=16, **options)
    game = config.make_game()
    torch.manual_seed(seed)
    net = build_network(config, game)
    if loud:
        with torch.no_grad():
            net.msg_fc.weight.mul_(20.0)
            net.out_fc2.weight.mul_(10.0)
    net.eval()
    return Checkpoint(path=Path("<random>"), config=config, game=game, net=net, epoch=0)


@pytest.fixture(scope="module")
def nocomm() -> Checkpoint:
    config = TrainConfig(game="parity", method="nocomm", hidden=16, epochs=20, eval_every=20,
                         eval_episodes=50)
    return train(config, quiet=True).checkpoint


@pytest.fixture(scope="module")
def dial_parity() -> Checkpoint:
    config = TrainConfig(game="parity", method="dial", epochs=300, eval_every=100,
                         eval_episodes=200)
    result = train(config, quiet=True)
    assert result.final["test_normalised"] == 1.0, "DIAL did not learn parity in 300 epochs"
    return result.checkpoint


def binary_entropy_bits(p: float) -> float:
    return -(p * math.log2(p) + (1 - p) * math.log2(1 - p))


# --- who receives ------------------------------------------------------------------------------


def test_receiving_agents_follow_each_games_routing() -> None:
    gen = torch.Generator().manual_seed(0)
    parity = make_game("parity")
    batch = parity.reset(8, gen)
    assert not receiving_agents(parity, batch, 0).any()
    assert receiving_agents(parity, batch, 1).tolist() == [[False, True]] * 8

    switch = make_game("switch", n_agents=3)
    batch = switch.reset(16, gen)
    assert not receiving_agents(switch, batch, 0).any()
    for t in range(1, switch.n_steps):
        assert torch.equal(receiving_agents(switch, batch, t), batch.state["in_room"][:, t])


# --- causal influence --------------------------------------------------------------------------


def test_copying_listener_has_one_bit_of_greedy_influence() -> None:
    ckpt = scripted_checkpoint(listens=True, gap=3.0)
    greedy = causal_influence(ckpt, n_episodes=64, policy="greedy")
    assert isinstance(greedy, CausalInfluence)
    assert greedy.cic_bits == pytest.approx(1.0, abs=1e-12)
    assert greedy.n_events == 64 and greedy.per_step_events == (0, 64)
    assert math.isnan(greedy.per_step_bits[0]) and greedy.per_step_bits[1] == greedy.cic_bits
    assert greedy.temperature is None and greedy.normalised_reward == 1.0
    assert greedy.cic_nats == pytest.approx(math.log(2))


@pytest.mark.parametrize("temperature", [0.5, 1.0, 4.0])
def test_softmax_influence_matches_the_closed_form(temperature: float) -> None:
    # pi(.|v) = (s, 1 - s) or (1 - s, s), s = sigmoid(gap / T): I(V; U) = 1 - H2(s) bits
    gap = 3.0
    result = causal_influence(scripted_checkpoint(True, gap), n_episodes=32,
                              temperature=temperature)
    s = 1.0 / (1.0 + math.exp(-gap / temperature))
    assert result.cic_bits == pytest.approx(1.0 - binary_entropy_bits(s), rel=1e-9)
    assert result.temperature == temperature


def test_deaf_listener_scores_exactly_zero() -> None:
    ckpt = scripted_checkpoint(listens=False)
    for policy in ("softmax", "greedy"):
        result = causal_influence(ckpt, n_episodes=64, policy=policy)
        assert result.cic_bits == 0.0 and result.per_step_bits[1] == 0.0
        assert result.n_events == 64


def test_nocomm_checkpoint_scores_exactly_zero(nocomm: Checkpoint) -> None:
    assert not nocomm.net.spec.listens  # no message input at all
    for policy in ("softmax", "greedy"):
        result = causal_influence(nocomm, n_episodes=200, policy=policy)
        assert result.cic_bits == 0.0
        assert result.n_events == 200  # agent 2 still *receives* at t = 1; it just ignores it


def test_trained_dial_listener_is_influenced(dial_parity: Checkpoint) -> None:
    greedy = causal_influence(dial_parity, n_episodes=200, policy="greedy")
    soft = causal_influence(dial_parity, n_episodes=200)
    assert greedy.normalised_reward == 1.0
    assert greedy.cic_bits > 0.9
    assert 0.0 < soft.cic_bits < greedy.cic_bits


def _naive_cic(ckpt: Checkpoint, n_episodes: int, seed: int, policy: str,
               temperature: float) -> tuple[float, float]:
    """One network call per counterfactual message, mutual information written out in numpy."""
    cfg, game, net = ckpt.config, ckpt.game, ckpt.net
    bits, k = game.message_bits, 2**game.message_bits
    b, n, n_act = n_episodes, game.n_agents, game.n_actions
    dru = DRU(cfg.sigma, cfg.threshold)
    batch = game.reset(b, torch.Generator().manual_seed(seed), split="test")
    h = net.initial_state(b)
    prev_action = torch.full((b, n), n_act, dtype=torch.long)
    prev_message = torch.full((b, n), k, dtype=torch.long) if cfg.method == "rial" else None
    sent, task, total, events, reward_sum = None, None, 0.0, 0, torch.zeros(b)
    with torch.inference_mode():
        for t in range(game.n_steps):
            alive = ~batch.done
            obs = game.observe(batch, t)
            incoming = game.receive(batch, t, sent)
            mask = game.action_mask(batch, t)
            if game.obs_kind == "image" and t == 0:
                task = net.task_gates(obs)
            recv = receiving_agents(game, batch, t) & alive[:, None]
            dists = []
            for v in range(k):
                heard = torch.where(recv[..., None], index_to_bits(torch.tensor(v), bits),
                                    incoming)
                q, _, _ = net(obs, heard, prev_action, h, prev_message, task, step=t)
                q = q.double().masked_fill(~mask, float("-inf"))
                if policy == "softmax":
                    dists.append(torch.softmax(q / temperature, -1).numpy())
                else:
                    dists.append(torch.nn.functional.one_hot(q.argmax(-1), n_act).double().numpy())
            p = np.stack(dists)  # (K, B, n, A)
            for e, a in zip(*np.nonzero(recv.numpy()), strict=True):
                pv = p[:, e, a]
                pbar = pv.mean(axis=0)
                for row in pv:
                    nz = row > 0
                    total += float(np.sum(row[nz] * np.log2(row[nz] / pbar[nz]))) / k
                events += 1
            q, m_out, h = net(obs, incoming, prev_action, h, prev_message, task, step=t)
            actions = q.masked_fill(~mask, float("-inf")).argmax(-1)
            if cfg.method == "dial":
                sent = dru(m_out, training=False)
            else:
                prev_message = m_out.argmax(-1)
                sent = index_to_bits(prev_message, bits)
            reward, _ = game.step(batch, t, actions, sent)
            reward_sum += reward
            prev_action = actions
    return total / events, float(reward_sum.mean())


@pytest.mark.parametrize(
    "options",
    [
        {"game": "switch", "method": "dial"},
        {"game": "switch", "method": "rial", "share_parameters": False},
        {"game": "parity", "method": "dial", "share_parameters": False},
        {"game": "colour-digit", "method": "rial", "message_bits": 2},
    ],
    ids=["switch-dial", "switch-rial-ns", "parity-dial-ns", "colour-digit-rial-2bits"],
)
def test_batched_counterfactuals_match_one_call_per_message(options: dict) -> None:
    ckpt = random_checkpoint(seed=4, loud=True, **options)
    n_episodes = 24
    for policy, temperature in (("softmax", 0.1), ("greedy", 1.0)):
        result = causal_influence(ckpt, n_episodes=n_episodes, seed=5, policy=policy,
                                  temperature=temperature)
        assert result.n_events > 0
        expected, reward = _naive_cic(ckpt, n_episodes, 5, policy, temperature)
        assert result.cic_bits == pytest.approx(expected, rel=1e-6)
        assert result.mean_reward == reward
        if policy == "softmax":
            assert result.cic_bits > 1e-3  # an untrained C-Net does react to what it hears
    # the factual trajectory is the evaluation's
    assert result.mean_reward == evaluate(ckpt, episodes=n_episodes, seed=5)["mean_reward"]


def test_switch_events_are_the_steps_someone_hears_the_bulb() -> None:
    ckpt = random_checkpoint(seed=1, game="switch", method="dial")
    result = causal_influence(ckpt, n_episodes=50, seed=2)
    with torch.inference_mode():
        trace = rollout(ckpt.net, ckpt.game, 50, torch.Generator().manual_seed(2),
                        channel=get_channel("dial", ckpt.game.message_bits), dru=DRU(),
                        split="test")
    alive = trace.alive.sum(dim=1).tolist()  # exactly one agent is in the room per day
    assert result.per_step_events == (0, *alive[1:])
    assert result.n_events == sum(alive[1:])


def test_network_mode_is_restored() -> None:
    ckpt = random_checkpoint(game="parity", method="dial")
    ckpt.net.train()
    causal_influence(ckpt, n_episodes=8)
    message_ablation(ckpt, n_episodes=8)
    assert ckpt.net.training


# --- ablations ---------------------------------------------------------------------------------


def test_ablations_change_nothing_for_a_nocomm_checkpoint(nocomm: Checkpoint) -> None:
    for mode in ("zero", "shuffle", "random"):
        result = message_ablation(nocomm, mode=mode, n_episodes=300)
        assert isinstance(result, MessageAblation)
        assert result.ablated_mean_reward == result.intact_mean_reward
        assert result.drop == 0.0


def test_ablations_change_nothing_for_a_deaf_listener() -> None:
    ckpt = scripted_checkpoint(listens=False)
    for mode in ("zero", "shuffle", "random"):
        result = message_ablation(ckpt, mode=mode, n_episodes=300)
        assert result.ablated_mean_reward == result.intact_mean_reward
        assert abs(result.intact_normalised) < 0.25  # it cannot know s1


@pytest.mark.parametrize("mode", ["shuffle", "random"])
def test_scrambled_messages_break_a_copying_listener(mode: str) -> None:
    result = message_ablation(scripted_checkpoint(listens=True), mode=mode, n_episodes=400)
    assert result.intact_normalised == 1.0
    assert abs(result.ablated_normalised) < 0.25
    assert result.drop == pytest.approx(1.0 - result.ablated_normalised)


def test_zero_messages_break_a_copying_listener_half_the_time() -> None:
    # hearing "0" always, the listener is right exactly when s1 = 0
    result = message_ablation(scripted_checkpoint(listens=True), mode="zero", n_episodes=400)
    assert abs(result.ablated_normalised) < 0.25


@pytest.mark.parametrize("mode", ["shuffle", "random"])
def test_trained_dial_listener_loses_its_reward(dial_parity: Checkpoint, mode: str) -> None:
    result = message_ablation(dial_parity, mode=mode, n_episodes=400)
    assert result.intact_normalised == 1.0
    assert result.ablated_normalised < 0.25
    assert result.ablated_mean_reward < result.intact_mean_reward


def test_intact_reward_is_the_evaluation() -> None:
    ckpt = random_checkpoint(seed=2, game="switch", method="rial")
    result = message_ablation(ckpt, mode="zero", n_episodes=40, seed=7)
    assert result.intact_mean_reward == evaluate(ckpt, episodes=40, seed=7)["mean_reward"]


def test_shuffle_permutes_messages_among_receivers_of_the_same_agent() -> None:
    gen = torch.Generator().manual_seed(0)
    b, n, bits = 200, 3, 2
    receivers = torch.rand(b, n, generator=gen) < 0.4
    incoming = torch.randint(0, 2, (b, n, bits), generator=gen).float() * receivers[..., None]
    incoming[~receivers] = 7.0  # non-receivers' inputs must stay put
    out = _shuffle_within_receivers(incoming, receivers, torch.Generator().manual_seed(1))
    assert torch.equal(out[~receivers], incoming[~receivers])
    for a in range(n):
        got, had = out[receivers[:, a], a], incoming[receivers[:, a], a]
        # the same multiset of messages, in a different order
        assert sorted(map(tuple, got.tolist())) == sorted(map(tuple, had.tolist()))
        assert not torch.equal(got, had)


def test_random_and_shuffle_leave_switch_agents_outside_the_room_alone() -> None:
    ckpt = random_checkpoint(seed=4, game="switch", method="dial")
    for mode in ("random", "shuffle"):
        probe = _ReceiverProbe(ckpt.game)
        hook = Intervention({"shuffle": "permute"}.get(mode, mode), seed=0).hook(
            lambda probe=probe: probe.receivers)
        seen: list[tuple[Tensor, Tensor]] = []

        def spy(t: int, incoming: Tensor, hook=hook, probe=probe, seen=seen) -> Tensor:
            out = hook(t, incoming)
            seen.append((probe.receivers.clone(), out))
            return out

        with torch.inference_mode():
            rollout(ckpt.net, probe, 64, torch.Generator().manual_seed(0),
                    channel=get_channel("dial", probe.message_bits), dru=DRU(), split="test",
                    channel_hook=spy)
        assert not seen[0][0].any()  # nobody hears anything on day 1
        for receivers, out in seen:
            assert receivers.sum(dim=1).le(1).all()
            assert (out[~receivers] == 0).all()
        heard = torch.cat([out[receivers] for receivers, out in seen[1:]])
        assert 0 < heard.mean() < 1  # both bulb states occur


def test_ablation_stream_is_not_the_episode_stream() -> None:
    a = torch.rand(8, generator=ablation_generator(0))
    assert not torch.equal(a, torch.rand(8, generator=torch.Generator().manual_seed(0)))
    assert torch.equal(a, torch.rand(8, generator=ablation_generator(0)))
    assert not torch.equal(a, torch.rand(8, generator=ablation_generator(1)))


# --- the report --------------------------------------------------------------------------------


def test_report_is_plain_json() -> None:
    ckpt = scripted_checkpoint(listens=True)
    report = communication_report(ckpt, n_episodes=100, seed=3)
    text = json.dumps(report, allow_nan=False)
    assert json.loads(text) == report
    assert report["game"] == "parity" and report["method"] == "dial"
    assert report["intact"]["normalised_reward"] == 1.0
    assert report["cic_greedy"]["cic_bits"] == pytest.approx(1.0)
    assert report["cic"]["policy"] == "softmax" and report["cic"]["temperature"] == 1.0
    assert report["cic"]["per_step_bits"][0] is None
    assert set(report["ablations"]) == {"zero", "shuffle", "random"}
    for mode, part in report["ablations"].items():
        expected = message_ablation(ckpt, mode=mode, n_episodes=100, seed=3).to_dict()
        assert part == expected


# --- errors ------------------------------------------------------------------------------------


def test_bad_arguments_are_refused() -> None:
    ckpt = scripted_checkpoint(listens=True)
    with pytest.raises(ProtocolscopeError, match="policy"):
        causal_influence(ckpt, policy="sample")
    with pytest.raises(ProtocolscopeError, match="temperature"):
        causal_influence(ckpt, temperature=0.0)
    with pytest.raises(ProtocolscopeError, match="n_episodes"):
        causal_influence(ckpt, n_episodes=0)
    with pytest.raises(ProtocolscopeError, match="seed"):
        message_ablation(ckpt, seed=-1)
    with pytest.raises(ProtocolscopeError, match="mode"):
        message_ablation(ckpt, mode="silence")
    with pytest.raises(ProtocolscopeError, match="n_episodes"):
        communication_report(ckpt, n_episodes=2.5)


def test_more_than_eight_bits_is_refused() -> None:
    config = TrainConfig(game="multi-step", method="dial", message_bits=9, hidden=16)
    game = config.make_game()
    ckpt = Checkpoint(path=Path("<big>"), config=config, game=game,
                      net=build_network(config, game), epoch=0)
    with pytest.raises(ProtocolscopeError, match="message_bits must be <= 8, got 9"):
        causal_influence(ckpt)


def test_a_protocol_has_formed_where_the_shuffled_messages_cost_reward() -> None:
    from protocolscope import load_checkpoint
    from protocolscope.analysis import formed_fraction, protocol_formed

    trained = Path(__file__).resolve().parents[1] / "trained"
    dial = load_checkpoint(trained / "switch3_dial" / "checkpoint.pt")
    nocomm = load_checkpoint(trained / "switch3_nocomm" / "checkpoint.pt")
    found = protocol_formed(dial, n_episodes=300, seed=1)
    ablation = message_ablation(dial, "shuffle", n_episodes=300, seed=1)
    assert found.formed and found.p_value < 1e-6
    assert found.drop == pytest.approx(ablation.drop, abs=1e-6)  # the same shuffles (float32)
    silent = protocol_formed(nocomm, n_episodes=300, seed=1)
    assert not silent.formed and silent.drop == 0 and silent.p_value == 1.0
    both = formed_fraction([dial, nocomm], names=["dial", "nocomm"], n_episodes=300, seed=1)
    assert (both.n_formed, both.fraction) == (1, 0.5)
    assert str(both).startswith("1 of 2 runs formed a protocol")
    with pytest.raises(ProtocolscopeError, match="alpha must be in"):
        protocol_formed(dial, alpha=0)


def test_shuffle_test_by_hand() -> None:
    from scipy.stats import t as student_t

    from protocolscope.analysis import shuffle_test

    intact, shuffled = np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.5, 1.0, 3.5, 2.0])
    formed, drop, p = shuffle_test(intact, shuffled, oracle=2.0, alpha=0.5)
    assert drop == pytest.approx((0.5 + 1.0 - 0.5 + 2.0) / 4 / 2.0)
    # the naive paired t: mean difference over its standard error, one-sided
    d = intact - shuffled
    t = d.mean() / (d.std(ddof=1) / math.sqrt(len(d)))
    assert p == pytest.approx(student_t.sf(t, df=len(d) - 1))
    assert formed == (p < 0.5)
    assert shuffle_test(intact, intact, oracle=1.0) == (False, 0.0, 1.0)  # nothing moved
    with pytest.raises(ProtocolscopeError, match="two 1-d arrays of one length"):
        shuffle_test(intact, shuffled[:3], oracle=1.0)
