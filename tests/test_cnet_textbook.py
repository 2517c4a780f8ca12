"""The folded C-Net against the paper's (protocolscope.model.cnet_reference) on the same
weights: z is materialised (the sum of the lookups, TaskNet and MsgNet), then projected
by the first GRU's W_ih.  Same outputs and same gradients, over two steps (so the
recurrent path counts too)."""

import pytest
import torch

from protocolscope.config import TrainConfig
from protocolscope.model.cnet_reference import reference_step
from protocolscope.model.network import build_network

ORIGINAL = {"bn_stats": "per-agent", "receiver_layout": "full", "gru": "torch7",
            "bn_gamma_init": "uniform", "input_bn": True}


@pytest.mark.parametrize("game,method,share,extra", [
    ("switch", "dial", True, {}), ("switch", "dial", False, {}), ("switch", "rial", True, {}),
    ("multi-step", "dial", True, {}), ("colour-digit", "rial", False, {}),
    ("switch", "dial", False, {"gru": "torch7"}),
    ("multi-step", "dial", True, ORIGINAL),  # per-agent statistics: columns vs rows
    ("colour-digit", "rial", True, {**ORIGINAL, "rial_receiver": "one-hot"}),
])
def test_folded_cnet_equals_the_textbook_one(game, method, share, extra):
    cfg = TrainConfig(game=game, method=method, share_parameters=share, hidden=16, **extra)
    g = cfg.make_game()
    torch.manual_seed(0)
    net = build_network(cfg, g).double().eval()
    with torch.no_grad():  # batch norm statistics that are not the identity
        for module in net.modules():
            for name in ("running_mean", "running_var"):
                if hasattr(module, name) and isinstance(getattr(module, name), torch.Tensor):
                    getattr(module, name).uniform_(0.5, 1.5)
    gen = torch.Generator().manual_seed(1)
    batch = g.reset(4, gen)
    b, n, bits = 4, g.n_agents, g.message_bits
    obs = g.observe(batch, 0)
    obs = obs.double() if obs.is_floating_point() else obs
    inputs = [(torch.rand(b, n, bits, generator=gen, dtype=torch.float64),
               torch.randint(0, g.n_actions + 1, (b, n), generator=gen),
               torch.randint(0, 2**bits + 1, (b, n), generator=gen)) for _ in range(2)]

    def run(forward):
        net.zero_grad()
        h, total = None, 0.0
        outs = []
        for step, (incoming, prev, prev_m) in enumerate(inputs):
            q, m, h = forward(obs, incoming, prev, h, prev_m, step)
            outs.append(torch.cat([q, m], -1))
            total = total + (outs[-1] * torch.linspace(0.5, 1.5, outs[-1].shape[-1],
                                                        dtype=torch.float64)).sum()
        total.backward()
        return torch.stack(outs), {k: p.grad.clone() for k, p in net.named_parameters()
                                   if p.grad is not None}

    folded_out, folded_grads = run(
        lambda o, i, p, h, pm, s: net(o, i, p, h, pm if method == "rial" else None, step=s))
    book_out, book_grads = run(
        lambda o, i, p, h, pm, s: reference_step(net, o, i, p, h, pm, s))
    torch.testing.assert_close(folded_out, book_out)
    assert folded_grads.keys() == book_grads.keys()
    for name, grad in folded_grads.items():
        torch.testing.assert_close(grad, book_grads[name], msg=name)
