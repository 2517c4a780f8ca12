"""The C-Net as the paper writes it (section 6.1): the reference that the fast network
of :mod:`protocolscope.model.cnet` must equal.

One step, for every agent of every episode, on a :class:`~protocolscope.model.cnet.CNet`'s own
weights::

    z  = TaskNet(o) + MsgNet(m_in) + Lookup(u_prev) + Lookup(a) [+ Lookup(m_prev), RIAL]
    h1 = GRU(z, h1);  h2 = GRU(h1, h2)
    Q_u, m_out = MLP[H -> H -> |U| + M](h2)

Here ``z`` is materialised and projected by the first GRU's input weights, as written.
The fast path (:class:`~protocolscope.model.cnet.CNetStepper`) folds the projection into the
lookup table and the message weights instead and prepares the weights once per rollout;
``tests/test_cnet_textbook.py`` holds the two equal in outputs and gradients.  This
module is for reading and testing, not for training: it is several matmuls slower.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from protocolscope.model.cnet import CNet


def reference_step(net: CNet, obs: Tensor, incoming: Tensor, prev_action: Tensor,
                   h: tuple[Tensor, Tensor] | None, prev_message: Tensor | None = None,
                   step: int = 0) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor]]:
    """:meth:`CNet.forward` of ``net``, computed the paper's way (module docstring).

    Arguments and results are those of :meth:`CNet.forward` (without a cached task
    embedding or ``agents=``); the recurrent state is in the network's (G, R, H) layout.
    """
    spec, off = net.spec, net.lookup_offsets
    g, hidden = spec.groups, spec.hidden
    table = net.lookup.view(g, net.vocab, hidden)
    groups = torch.arange(g).unsqueeze(1)
    b, n = prev_action.shape

    def lookup(index: Tensor) -> Tensor:  # (B, n) indices into one block -> (G, R, H)
        return table[groups, net.to_groups(index)]

    agents = torch.arange(n).expand(b, n)
    z = lookup(prev_action + off["action"]) + lookup(agents + off["agent"])
    if spec.obs_kind == "discrete":
        z = z + lookup(obs + off["obs"])
    else:
        z = z + net.embed_task(obs)
    if spec.own_message_input:
        z = z + lookup(prev_message + off["own_message"])
    if spec.listens:
        x = net.to_groups(net.message_features(incoming, step))
        z = z + net.msg_fc(x if spec.message_one_hot else net.msg_bn(x, step))
    gi = torch.bmm(z, net.gru1.w_ih) + net.gru1.b_ih  # the input projection, as written
    h1 = net.gru1.from_input_gates(gi, None if h is None else h[0])
    h2 = net.gru2(h1, None if h is None else h[1])
    out = net.from_groups(net.out_fc2(F.relu(net.out_fc1(h2))), b)
    n_actions = spec.n_actions
    return out[..., :n_actions], out[..., n_actions:], (h1, h2)
