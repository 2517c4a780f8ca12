"""The prepared network of a rollout (``CNet.stepper``) and the time-batched target
(``CNet.forward_sequence``) against step-by-step ``forward`` calls: same outputs, and
the message batch norm's per-step running statistics move the same way."""

import copy
import dataclasses

import pytest
import torch

from protocolscope.config import TrainConfig
from protocolscope.errors import ProtocolscopeError
from protocolscope.network import build_network
from protocolscope.population import stack_networks

CASES = [
    ("switch", "dial", True, {}), ("switch", "dial", False, {}),
    ("switch", "rial", True, {}), ("switch", "nocomm", False, {}),
    ("switch", "dial", True, {"message_relu": True}),
    ("multi-step", "dial", True, {}), ("colour-digit", "rial", False, {}),
]


def _net(game_name, method, share, extra, population):
    cfg = TrainConfig(game=game_name, method=method, share_parameters=share, hidden=16,
                      **extra)
    game = cfg.make_game()
    nets = []
    for k in range(population):
        torch.manual_seed(k)
        nets.append(build_network(dataclasses.replace(cfg, seed=k), game))
    net = nets[0] if population == 1 else stack_networks(nets)
    return net.double().train(), game


def _episode_inputs(net, game, b, gen):
    """T steps of inputs as a rollout would feed them (random actions and messages)."""
    spec = net.spec
    batch = game.reset(b, gen)
    steps = game.n_steps
    obs = torch.stack([game.observe(batch, t) for t in range(steps)])
    if obs.is_floating_point():
        obs = obs.double()
    incoming = torch.rand(steps, b, game.n_agents, game.message_bits, generator=gen,
                          dtype=torch.float64)
    prev_action = torch.randint(0, game.n_actions + 1, (steps, b, game.n_agents),
                                generator=gen)
    prev_message = None
    if spec.own_message_input:
        prev_message = torch.randint(0, 2**spec.message_bits + 1, (steps, b, game.n_agents),
                                     generator=gen)
    return obs, incoming, prev_action, prev_message


@pytest.mark.parametrize("population", [1, 2])
@pytest.mark.parametrize("game_name,method,share,extra", CASES)
def test_forward_sequence_equals_forward_step_by_step(game_name, method, share, extra,
                                                      population):
    net, game = _net(game_name, method, share, extra, population)
    twin = copy.deepcopy(net)
    gen = torch.Generator().manual_seed(3)
    b = 4 * population
    obs, incoming, prev_action, prev_message = _episode_inputs(net, game, b, gen)
    image = net.spec.obs_kind == "image"
    with torch.no_grad():
        task = net.task_gates(obs[0]) if image else None
        h, qs, ms = None, [], []
        for t in range(game.n_steps):
            q, m, h = net(obs[t], incoming[t], prev_action[t], h,
                          None if prev_message is None else prev_message[t], task, step=t)
            qs.append(q)
            ms.append(m)
        task_twin = twin.task_gates(obs[0]) if image else None
        q_seq, m_seq = twin.forward_sequence(obs, incoming, prev_action, prev_message,
                                             task_twin)
    torch.testing.assert_close(q_seq, torch.stack(qs), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(m_seq, torch.stack(ms), rtol=1e-9, atol=1e-9)
    for (name, a), (_, b_) in zip(net.named_buffers(), twin.named_buffers(), strict=True):
        torch.testing.assert_close(a, b_, rtol=1e-9, atol=1e-9, msg=name)


@pytest.mark.parametrize("game_name,method,share,extra", CASES[:3])
def test_stepper_gradients_equal_forward_gradients(game_name, method, share, extra):
    """A rollout prepares the weights once (folded table, squeezed weights); its
    gradients are those of calling ``forward`` (which prepares every step)."""
    net, game = _net(game_name, method, share, extra, 1)
    twin = copy.deepcopy(net)
    gen = torch.Generator().manual_seed(4)
    obs, incoming, prev_action, prev_message = _episode_inputs(net, game, 4, gen)

    def loss(model, prepared):
        run = model.stepper() if prepared else None
        h, total = None, 0.0
        for t in range(game.n_steps):
            pm = None if prev_message is None else prev_message[t]
            if prepared:
                q, m, h = run(obs[t], incoming[t], prev_action[t], h, pm, None, step=t)
            else:
                q, m, h = model(obs[t], incoming[t], prev_action[t], h, pm, None, step=t)
            total = total + (q ** 2).sum() + m.sum()
        return total

    loss(net, True).backward()
    loss(twin, False).backward()
    for (name, p), (_, q) in zip(net.named_parameters(), twin.named_parameters(),
                                 strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-9, atol=1e-9, msg=name)


def test_forward_sequence_of_an_image_net_needs_the_task_gates():
    net, game = _net("colour-digit", "dial", True, {}, 1)
    obs, incoming, prev_action, _ = _episode_inputs(net, game, 4, torch.Generator())
    with pytest.raises(ProtocolscopeError, match="task_gates"):
        net.forward_sequence(obs, incoming, prev_action)
