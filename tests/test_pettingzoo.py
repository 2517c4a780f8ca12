"""PettingZoo environments and decentralised execution (docs/ecosystem.md).

The last tests are "centralised learning, decentralised execution, shown": agents
trained by the batched learner, then run one by one (each with only its own
observation and the bits it receives) in the PettingZoo env, play exactly the
episodes the batched rollout plays: same actions, messages and rewards.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("pettingzoo")

from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

import protocolscope  # noqa: E402
from protocolscope.algorithms import get_channel  # noqa: E402
from protocolscope.algorithms.rollout import rollout  # noqa: E402
from protocolscope.errors import ProtocolscopeError  # noqa: E402
from protocolscope.execution.play import Recorder  # noqa: E402
from protocolscope.interop.agents import AgentPolicy, decentralised_agents, play_decentralised  # noqa: E402
from protocolscope.interop.pettingzoo_env import parallel_env  # noqa: E402
from protocolscope.model.dru import DRU  # noqa: E402

GAME_NAMES = ("switch", "colour-digit", "multi-step", "parity", "lewis")


def random_episode(env, seed):
    """Play one episode with random legal actions; yield each step's observations."""
    observations, _ = env.reset(seed=seed)
    yield observations
    while env.agents:
        actions = {a: env.action_space(a).sample(mask=observations[a]["action_mask"])
                   for a in env.agents}
        observations, *_ = env.step(actions)
        yield observations


# --------------------------------------------------------------- PettingZoo API
@pytest.mark.parametrize("name", GAME_NAMES)
def test_parallel_api(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # the API test warns about problems
        parallel_api_test(parallel_env(name), num_cycles=100)


@pytest.mark.parametrize("name", GAME_NAMES)
def test_parallel_seed(name):
    parallel_seed_test(lambda: parallel_env(name))


@pytest.mark.parametrize("name", GAME_NAMES)
def test_observations_lie_in_their_spaces(name):
    env = parallel_env(name)
    env.action_space("agent_0").seed(0)
    for seed in range(3):
        for observations in random_episode(env, seed):
            for agent, obs in observations.items():
                assert env.observation_space(agent).contains(obs), (agent, obs)
    sample = env.action_space("agent_0").sample()
    assert set(sample) == {"action", "message"}
    assert env.action_space("agent_0").contains(sample)


def test_seeding_reproduces_episodes_and_sequences():
    def rooms(env, seed=None):
        env.reset(seed=seed)
        return env._batch.state["room"].tolist()

    a, b = parallel_env("switch"), parallel_env("switch")
    assert rooms(a, 3) == rooms(b, 3)
    assert [rooms(a) for _ in range(5)] == [rooms(b) for _ in range(5)]  # seeded sequence
    assert len({str(rooms(a, s)) for s in range(10)}) > 1
    # reset(seed=s) draws the episode that a batch of one draws from manual_seed(s)
    game = protocolscope.make_game("switch")
    batch = game.reset(1, torch.Generator().manual_seed(7))
    assert rooms(a, 7) == batch.state["room"].tolist()


# ------------------------------------------------------------------ the rules
def test_switch_bulb_reaches_only_the_agent_in_the_room():
    env = parallel_env("switch", n_agents=4, n_steps=10)
    checked = 0
    for seed in range(20):
        observations, _ = env.reset(seed=seed)
        previous_room = None
        while env.agents:
            in_room = [a for a, o in observations.items() if o["observation"] == 1]
            assert len(in_room) == 1
            for agent, obs in observations.items():
                if agent != in_room[0] or previous_room is None:
                    assert obs["messages"].tolist() == [0.0]  # out of the room: no bulb
                    assert obs["action_mask"].tolist() == [1, 0 if agent != in_room[0] else 1]
                else:  # the bulb as yesterday's visitor left it: only agent_1 switches it on
                    assert obs["messages"].tolist() == [float(previous_room == "agent_1")]
                    checked += 1
            # everyone sends bit 1 if they are agent_1; only the visitor's bit is the bulb
            actions = {a: {"action": 0, "message": np.array([int(a == "agent_1")], np.int8)}
                       for a in env.agents}
            previous_room = in_room[0]
            observations, *_ = env.step(actions)
    assert checked > 50


def test_parity_messages_arrive_one_step_later_and_only_to_agent_1():
    env = parallel_env("parity")
    observations, _ = env.reset(seed=0)
    assert all(o["messages"].tolist() == [0.0] for o in observations.values())
    assert observations["agent_1"]["action_mask"].tolist() == [1, 0]
    message = {"action": 0, "message": np.array([1], np.int8)}
    observations, rewards, terms, truncs, _ = env.step({"agent_0": message, "agent_1": message})
    assert observations["agent_1"]["messages"].tolist() == [1.0]
    assert observations["agent_0"]["messages"].tolist() == [0.0]
    assert observations["agent_1"]["action_mask"].tolist() == [1, 1]
    assert observations["agent_1"]["step"] == 1 and not any(terms.values())
    s1, s2 = (int(observations[a]["observation"]) for a in ("agent_0", "agent_1"))
    answer = {"action": s1 ^ s2, "message": np.array([0], np.int8)}
    _, rewards, terms, truncs, _ = env.step({"agent_0": message, "agent_1": answer})
    assert rewards == {"agent_0": 1.0, "agent_1": 1.0}
    assert all(terms.values()) and not any(truncs.values()) and env.agents == []


def test_illegal_and_malformed_actions():
    env = parallel_env("switch")
    observations, _ = env.reset(seed=0)
    outside = next(a for a, o in observations.items() if o["observation"] == 0)
    tell = {a: {"action": 0, "message": np.zeros(1, np.int8)} for a in env.agents}
    tell[outside] = {"action": 1, "message": np.zeros(1, np.int8)}
    _, rewards, terms, _, infos = env.step(tell)  # Tell from outside: falls back to None
    assert infos[outside] == {"illegal_action": 1}
    assert set(rewards.values()) == {0.0} and not any(terms.values())

    strict = parallel_env("switch", illegal_action="raise")
    observations, _ = strict.reset(seed=0)
    with pytest.raises(ProtocolscopeError, match="not legal at step 0"):
        strict.step(tell)
    noop = {"action": 0, "message": np.zeros(1, np.int8)}
    for bad in ({"action": 2}, {"action": 0, "message": [3]}, 1, {"message": [0]}):
        with pytest.raises(ProtocolscopeError, match="agent_0"):
            strict.step({**dict.fromkeys(strict.agents, noop), "agent_0": bad})
    with pytest.raises(ProtocolscopeError, match="missing"):
        strict.step({"agent_0": noop})
    with pytest.raises(ProtocolscopeError, match="unknown|no live agent"):
        strict.step({**dict.fromkeys(strict.agents, noop), "agent_9": noop})
    with pytest.raises(ProtocolscopeError, match="illegal_action"):
        parallel_env("switch", illegal_action="ignore")
    with pytest.raises(ProtocolscopeError, match="no option"):
        parallel_env("parity", n_agents=3)
    while strict.agents:
        strict.step(dict.fromkeys(strict.agents, noop))
    with pytest.raises(ProtocolscopeError, match="reset"):
        strict.step(dict.fromkeys(strict.possible_agents, noop))


# ------------------------------------------------------- decentralised execution
CONFIGS = {
    "switch-dial": dict(game="switch", method="dial", epochs=40),
    "parity-dial": dict(game="parity", method="dial", epochs=200),
    "colour-digit-dial-ns": dict(game="colour-digit", method="dial", share_parameters=False,
                                 epochs=40),
    "switch-rial": dict(game="switch", method="rial", epochs=40),
    "parity-nocomm": dict(game="parity", method="nocomm", epochs=40),
}


@pytest.fixture(scope="module")
def checkpoints():
    return {
        key: protocolscope.train(protocolscope.TrainConfig(
            hidden=16, eval_every=kw["epochs"], eval_episodes=50, **kw), quiet=True).checkpoint
        for key, kw in CONFIGS.items()
    }


@pytest.mark.parametrize("key", CONFIGS)
def test_decentralised_agents_replay_the_batched_rollout_exactly(checkpoints, key):
    ckpt = checkpoints[key]
    cfg, game, net = ckpt.config, ckpt.game, ckpt.net
    env = parallel_env(cfg.game, split="test", **game.config())
    agents = decentralised_agents(ckpt)
    assert [p.name for p in agents] == env.possible_agents
    n_episodes, seed = 25, 100
    for i in range(n_episodes):
        with torch.inference_mode():
            recorder = Recorder(game)
            trace = rollout(net, game, 1, torch.Generator().manual_seed(seed + i),
                    channel=get_channel(cfg.method, game.message_bits),
                    dru=DRU(cfg.sigma, cfg.threshold), split="test", observers=[recorder])
        rec = recorder.records
        observations, _ = env.reset(seed=seed + i)
        for policy in agents:
            policy.reset()
        t = 0
        while env.agents:
            actions = {}
            for a, policy in enumerate(agents):
                obs = observations[policy.name]
                np.testing.assert_array_equal(obs["messages"], rec["received"][t, 0, a].numpy())
                actions[policy.name] = policy.act(obs)
                np.testing.assert_allclose(policy.q_values, rec["q_values"][t, 0, a].numpy(),
                                           rtol=1e-5, atol=1e-6)
                assert actions[policy.name]["action"] == int(rec["actions"][t, 0, a])
                np.testing.assert_array_equal(actions[policy.name]["message"],
                                              rec["messages"][t, 0, a].numpy())
            observations, rewards, *_ = env.step(actions)
            assert rewards["agent_0"] == float(trace.rewards[t, 0])
            t += 1
        assert t == int(trace.alive[:, 0].sum())  # the episode ended on the same step

    # and the helper's mean reward is the batched rollout's, episode for episode
    played = play_decentralised(ckpt, n_episodes=n_episodes, seed=seed)
    with torch.inference_mode():
        batched = [float(rollout(net, game, 1, torch.Generator().manual_seed(seed + i),
                                 channel=get_channel(cfg.method, game.message_bits),
                                 dru=DRU(cfg.sigma, cfg.threshold),
                                 split="test").episode_reward[0]) for i in range(n_episodes)]
    assert played["mean_reward"] == pytest.approx(np.mean(batched), abs=1e-9)
    assert played["normalised_reward"] == pytest.approx(
        np.mean(batched) / game.oracle_reward(), abs=1e-9)


def test_ns_agent_networks_are_views_of_their_groups(checkpoints):
    net = checkpoints["colour-digit-dial-ns"].net
    rng = torch.random.get_rng_state()
    single = net.for_agent(1)
    assert torch.equal(torch.random.get_rng_state(), rng)  # no draw from the global RNG
    assert single.spec.groups == 1 and not single.training
    assert torch.equal(single.out_fc2.weight[0], net.out_fc2.weight[1])
    hdim = net.spec.hidden
    assert torch.equal(single.task_bn.bn.running_mean, net.task_bn.bn.running_mean[hdim:])
    with torch.no_grad():
        net.out_fc2.bias[1] += 1.0  # training the full network changes the view
        assert torch.equal(single.out_fc2.bias[0], net.out_fc2.bias[1])
        net.out_fc2.bias[1] -= 1.0
    assert checkpoints["switch-dial"].net.for_agent(2) is checkpoints["switch-dial"].net
    with pytest.raises(ProtocolscopeError, match="for_agent"):
        b = 1
        net(torch.zeros(b, 1, 2, 28, 28), torch.zeros(b, 1, 1),
            torch.zeros(b, 1, dtype=torch.long), (torch.zeros(1, 1, hdim),) * 2,
            agents=torch.zeros(b, 1, dtype=torch.long))


def test_agent_policy_refuses_a_network_in_training_mode(checkpoints):
    ckpt = checkpoints["parity-dial"]
    policy = AgentPolicy(ckpt.net, 0, "dial")
    env = parallel_env("parity")
    observations, _ = env.reset(seed=0)
    ckpt.net.train()
    try:
        with pytest.raises(ProtocolscopeError, match="training mode"):
            policy.act(observations["agent_0"])
    finally:
        ckpt.net.eval()
    assert set(policy.act(observations["agent_0"])) == {"action", "message"}
