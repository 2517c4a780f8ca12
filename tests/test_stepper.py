"""The prepared network of a rollout (``CNet.stepper``: weights folded and squeezed
once per rollout) against ``CNet.forward`` called step by step (which prepares every
call): same outputs, same gradients, same batch norm statistics, in every layout."""

import copy
import dataclasses

import pytest
import torch

from protocolscope.config import TrainConfig
from protocolscope.model.network import build_network
from protocolscope.model.population import stack_networks

CASES = [
    ("switch", "dial", True, {}), ("switch", "dial", False, {}),
    ("switch", "rial", True, {}), ("switch", "nocomm", False, {}),
    ("switch", "dial", True, {"message_relu": True}),
    ("multi-step", "dial", True, {}), ("colour-digit", "rial", False, {}),
    # the original code's network (issue 24): GRU.lua's cell, per-agent statistics, the
    # full channel, RIAL's one-hot receiver
    ("switch", "dial", False, {"gru": "torch7"}),
    ("colour-digit", "dial", True, {"gru": "torch7", "bn_stats": "per-agent",
                                    "receiver_layout": "full", "message_relu": True,
                                    "bn_gamma_init": "uniform", "input_bn": True}),
    ("colour-digit", "rial", True, {"rial_receiver": "one-hot", "receiver_layout": "full",
                                    "bn_stats": "per-agent"}),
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
    batch = game.reset(b, gen)
    steps, n = game.n_steps, game.n_agents
    obs = torch.stack([game.observe(batch, t) for t in range(steps)])
    if obs.is_floating_point():
        obs = obs.double()
    incoming = torch.rand(steps, b, n, game.message_bits, generator=gen, dtype=torch.float64)
    prev_action = torch.randint(0, game.n_actions + 1, (steps, b, n), generator=gen)
    prev_message = None
    if net.spec.own_message_input:
        prev_message = torch.randint(0, 2**net.spec.message_bits + 1, (steps, b, n),
                                     generator=gen)
    return obs, incoming, prev_action, prev_message


@pytest.mark.parametrize("population", [1, 2])
@pytest.mark.parametrize("game_name,method,share,extra", CASES)
def test_stepper_equals_forward_step_by_step(game_name, method, share, extra, population):
    net, game = _net(game_name, method, share, extra, population)
    twin = copy.deepcopy(net)
    inputs = _episode_inputs(net, game, 4 * population, torch.Generator().manual_seed(3))
    obs, incoming, prev_action, prev_message = inputs
    image = net.spec.obs_kind == "image"

    def play(model, prepared):
        run = model.stepper() if prepared else model
        task = run.task_gates(obs[0]) if image else None
        h, total, outputs = None, 0.0, []
        for t in range(game.n_steps):
            pm = None if prev_message is None else prev_message[t]
            q, m, h = run(obs[t], incoming[t], prev_action[t], h, pm, task, step=t)
            outputs += [q, m]
            total = total + (q ** 2).sum() + m.sum()
        total.backward()
        return outputs

    for got, want in zip(play(net, True), play(twin, False), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    for (name, p), (_, q) in zip(net.named_parameters(), twin.named_parameters(),
                                 strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-9, atol=1e-9, msg=name)
    for (name, a), (_, b) in zip(net.named_buffers(), twin.named_buffers(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
