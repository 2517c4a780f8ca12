"""C-Net, the agent network of section 6.1, for all agents at once.

Per agent and step::

    z = TaskNet(o) + MsgNet(m_in) + Lookup(u_prev) + Lookup(a) [+ Lookup(m_prev), RIAL]
    h1 = GRU(z, h1);  h2 = GRU(h1, h2)
    Q_u, m_out = MLP[H -> H -> |U| + M](h2)

``M`` is ``message_bits`` real values for DIAL, ``2**message_bits`` Q-values for
RIAL (word logits for policy gradient and Gumbel-softmax) and 0 for NoComm; policy
gradient adds one output, its value baseline (``extra_outputs``), after them.  With
``central_critic`` the extra outputs are each agent's features for a centralised critic
(:meth:`CNet.central_value`: one MLP per run over all agents' features, MAPPO's value in
training; execution never calls it).
TaskNet is a lookup for discrete observations (switch, parity) and a 2-layer MLP
[C*28*28 -> H -> H] with batch norm after the first layer for images, and the same MLP
[d -> H -> H] for float vectors (``obs_kind="vector"``, someone else's environment:
protocolscope/games/parallel_env.py).  MsgNet is batch norm on the incoming bits
(statistics per time step, see :class:`StepBatchNorm`), then a linear layer to H.

Parameter sharing and the paper's "-NS" variant are the same code: every weight
carries a leading *group* dimension G, with G = 1 (shared: all B*n rows in one
group, the agent index an input) or G = n (NS: agent a's B rows use weights [a]).
Every layer is a batched matmul over groups (``torch.baddbmm``), so both modes
make one call per layer for all agents, never a loop over agents.

All discrete inputs (observation, previous action, agent index, previous own
message) go through one ``embedding_bag(mode="sum")`` over a single table: one
kernel instead of three or four lookups and adds.

The embedding ``z`` only ever enters the first GRU through its input projection
``W_ih z``, and that is linear: ``W_ih (E_1 + E_2 + MsgNet + TaskNet) = W_ih E_1 +
...``.  So the lookup table is projected first (a few rows times ``W_ih``) and the
bag sums projected rows; the message and image paths are projected the same way.
This computes the same function with the same gradients as materialising ``z``,
but skips one (B*n x H x 3H) matmul per step, forward and backward.  The image
embedding, constant over an episode, is projected once per episode
(:meth:`CNet.task_gates`).

A rollout calls the network T times with the same weights, so it asks for a
:class:`CNetStepper` (:meth:`CNet.stepper`) once and steps that: the projected table,
the folded message weights and biases and the squeezed weights are computed once per
rollout instead of once per step (``forward`` is a stepper built for one call).

Decentralised execution runs one agent alone (:mod:`protocolscope.interop.agents`):
``forward(..., agents=)`` names the agent of each column (shared mode), and
:meth:`CNet.for_agent` gives agent ``a``'s own one-group network in NS mode.
In eval mode (batch norm on running statistics) a row's output never depends on
the other rows, so an agent alone computes what it computes inside the batch.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from protocolscope.errors import require

#: observation kinds that go through the task MLP: images, and the float vectors of
#: environments such as PettingZoo's MPE (``obs_shape = (d,)``); "discrete" is a lookup
TASK_MLP_KINDS = ("image", "vector")


@dataclass(frozen=True)
class CNetSpec:
    """Shapes of a C-Net, derived from a game and a method."""

    n_agents: int
    n_actions: int
    message_bits: int
    message_outputs: int  # DIAL: bits, RIAL: 2**bits, NoComm: 0
    obs_kind: str  # "discrete", "image" or "vector"
    obs_size: int = 0  # discrete observations
    obs_shape: tuple[int, ...] = ()  # image and vector observations
    hidden: int = 128
    n_steps: int = 1  # episode length: the message batch norm keeps statistics per step
    share_parameters: bool = True
    listens: bool = True  # False for NoComm: no MsgNet, incoming messages ignored
    own_message_input: bool = False  # RIAL: last own message is an input
    identical_init: bool = False  # NS: every group starts with group 0's weights
    message_relu: bool = False  # MsgNet = ReLU(Linear(BN(m))), the original code's
    input_bn: bool = False  # batch norm on the image pixels before TaskNet (the original's)
    bn_eval: str = "running"  # "batch": eval mode normalises with the batch's statistics
    population: int = 1  # S independent runs stacked on the group axis (population.py)
    extra_outputs: int = 0  # outputs after the message head (policy gradient's value)
    central_critic: bool = False  # an MLP over all agents' extra outputs: one value (MAPPO)
    # the original code's network (docs/learners.md, "Where the original code differs")
    bn_gamma_init: str = "one"  # "uniform": every batch norm scale starts U(0, 1) (Torch7)
    bn_stats: str = "pooled"  # "per-agent": statistics over each agent's B rows (shared mode)
    receiver_layout: str = "slot"  # "full": the n x bits channel, own slot zeroed (2 agents)
    message_one_hot: bool = False  # RIAL: MsgNet = Linear(one-hot(message)), no batch norm
    gru: str = "pytorch"  # "torch7": candidate tanh(W x + U (r * h)), code/module/GRU.lua

    @property
    def bn_split(self) -> int:
        """Row-interleaved sub-batches each batch norm keeps apart: n agents with
        ``bn_stats="per-agent"`` in shared mode, else 1 (NS groups are per agent already)."""
        return self.n_agents if self.bn_stats == "per-agent" and self.share_parameters else 1

    @property
    def message_width(self) -> int:
        """Features of MsgNet's input: bits (or 2**bits one-hot) per slot, n slots "full"."""
        per_slot = 2**self.message_bits if self.message_one_hot else self.message_bits
        return per_slot * (self.n_agents if self.receiver_layout == "full" else 1)

    @property
    def member_groups(self) -> int:
        """Weight groups of one run: 1 shared, n without sharing."""
        return 1 if self.share_parameters else self.n_agents

    @property
    def groups(self) -> int:
        return self.population * self.member_groups


def _uniform(shape: tuple[int, ...], fan_in: int) -> nn.Parameter:
    bound = 1.0 / math.sqrt(fan_in)
    return nn.Parameter(torch.empty(shape).uniform_(-bound, bound))


def group_affine(bias: Tensor, x: Tensor, weight: Tensor) -> Tensor:
    """bias + x @ weight for every group: (G,1,out) + (G,R,in) @ (G,in,out).

    With one group this is a plain ``addmm``: on CPU, ``baddbmm`` with a batch of
    one is several times slower than ``addmm`` for these shapes (docs/performance.md).
    A 2-D ``x`` is one group already squeezed (:class:`CNetStepper`'s rows).
    """
    if x.dim() == 2:
        return torch.addmm(bias, x, weight)
    if x.shape[0] == 1:  # squeeze, not [0]: its backward is a view, not zeros + copy
        return torch.addmm(bias.squeeze(0), x.squeeze(0), weight.squeeze(0)).unsqueeze(0)
    return torch.baddbmm(bias, x, weight)


def group_mm(x: Tensor, weight: Tensor) -> Tensor:
    """x @ weight for every group, (G, R, in) @ (G, in, out); ``mm`` for one group."""
    if x.shape[0] == 1:
        return torch.mm(x.squeeze(0), weight.squeeze(0)).unsqueeze(0)
    return torch.bmm(x, weight)


class GroupLinear(nn.Module):
    """G independent linear layers applied to (G, R, in) in one ``baddbmm``."""

    def __init__(self, groups: int, d_in: int, d_out: int) -> None:
        super().__init__()
        self.weight = _uniform((groups, d_in, d_out), d_in)
        self.bias = _uniform((groups, 1, d_out), d_in)

    def forward(self, x: Tensor) -> Tensor:
        return group_affine(self.bias, x, self.weight)


def _batch_norm(x: Tensor, mean: Tensor, var: Tensor, weight: Tensor, bias: Tensor,
                training: bool, batch_stats_at_eval: bool, momentum: float,
                eps: float) -> Tensor:
    """``F.batch_norm``; in eval mode with ``batch_stats_at_eval`` the batch's own
    statistics normalise (as the original code, which never left training mode) and
    the running statistics are neither used nor updated."""
    if torch.compiler.is_compiling():
        return _batch_norm_ops(x, mean, var, weight, bias, training, batch_stats_at_eval,
                               momentum, eps)
    if not training and batch_stats_at_eval:
        return F.batch_norm(x, None, None, weight, bias, True, 0.0, eps)
    return F.batch_norm(x, mean, var, weight, bias, training, momentum, eps)


def _batch_norm_ops(x: Tensor, mean: Tensor, var: Tensor, weight: Tensor, bias: Tensor,
                    training: bool, batch_stats_at_eval: bool, momentum: float,
                    eps: float) -> Tensor:
    """:func:`_batch_norm` as elementwise operations and reductions, for the compiled
    epoch (protocolscope.training.compiled).  ``native_batch_norm_backward`` cannot be traced
    here: its meta function gives its input gradient the output gradient's strides, the
    CPU kernel gives it contiguous ones, and AOTAutograd's backward then fails to view
    it ("view size is not compatible", every population); and written out, inductor
    fuses it with its neighbours."""
    if training or batch_stats_at_eval:
        mu, v = x.mean(0), x.var(0, unbiased=False)
        if training:  # as F.batch_norm: the running variance is the unbiased one
            n = x.shape[0]
            mean.mul_(1 - momentum).add_(mu.detach(), alpha=momentum)
            var.mul_(1 - momentum).add_(v.detach() * (n / (n - 1)), alpha=momentum)
    else:
        mu, v = mean, var
    return (x - mu) * torch.rsqrt(v + eps) * weight + bias


def split_columns(x: Tensor, split: int) -> Tensor:
    """(G, R, F) rows -> (R / split, G * split * F) columns: each group's rows hold
    ``split`` interleaved sub-batches (shared mode: row b * n + a is agent a), and every
    (group, sub-batch, feature) gets its own column, so batch norm keeps them apart."""
    g, r, f = x.shape
    return x.view(g, r // split, split, f).permute(1, 0, 2, 3).reshape(r // split, -1)


def merge_columns(y: Tensor, groups: int, split: int) -> Tensor:
    """The inverse of :func:`split_columns`: (R / split, G * split * F) -> (G, R, F)."""
    rows = y.shape[0]
    return y.view(rows, groups, split, -1).permute(1, 0, 2, 3).reshape(groups, rows * split, -1)


def shared_affine(p: Tensor, groups: int, split: int) -> Tensor:
    """A (G * F) scale or shift repeated over ``split`` sub-batches: (G * split * F)."""
    return p if split == 1 else p.view(groups, 1, -1).expand(-1, split, -1).reshape(-1)


class GroupBatchNorm(nn.Module):
    """Batch norm with separate statistics and affine parameters per group.

    ``split > 1`` (``bn_stats="per-agent"``) keeps separate statistics for each of the
    ``split`` row-interleaved sub-batches of a group (each agent's B rows), with the
    scale and shift shared, as the original code's per-(step, agent) network copies.
    """

    def __init__(self, groups: int, features: int, batch_stats_at_eval: bool = False,
                 split: int = 1) -> None:
        super().__init__()
        self.groups, self.features, self.split = groups, features, split
        self.batch_stats_at_eval = batch_stats_at_eval
        self.bn = nn.BatchNorm1d(groups * features)
        if split > 1:  # statistics per (group, sub-batch, feature); parameters per group
            self.bn.running_mean = torch.zeros(groups * split * features)
            self.bn.running_var = torch.ones(groups * split * features)

    def forward(self, x: Tensor) -> Tensor:  # (G, R, F)
        g, r, f = x.shape
        bn, k = self.bn, self.split
        cols = x.transpose(0, 1).reshape(r, g * f) if k == 1 else split_columns(x, k)
        y = _batch_norm(cols, bn.running_mean, bn.running_var, shared_affine(bn.weight, g, k),
                        shared_affine(bn.bias, g, k), self.training, self.batch_stats_at_eval,
                        bn.momentum, bn.eps)
        if self.training:  # what nn.BatchNorm1d counts (unused: momentum is set)
            bn.num_batches_tracked.add_(1)
        return y.view(r, g, f).transpose(0, 1) if k == 1 else merge_columns(y, g, k)


class StepBatchNorm(nn.Module):
    """Batch norm of the incoming messages, with running statistics per time step.

    What an agent receives depends on the step (on step 1 nobody has sent anything
    yet), so one running average over all steps describes no step: evaluation, which
    uses running statistics, would normalise differently from training, which uses
    each step's batch statistics.  Measured on a colour-digit DIAL run: 0.87
    normalised reward with batch statistics, -0.03 with one shared running average,
    0.89 with per-step running statistics (docs/learners.md).  The affine
    parameters are shared over steps; statistics and parameters are per group.
    """

    def __init__(self, groups: int, features: int, n_steps: int,
                 batch_stats_at_eval: bool = False, split: int = 1) -> None:
        super().__init__()
        self.momentum, self.eps = 0.1, 1e-5
        self.groups, self.split = groups, split  # split: as GroupBatchNorm's
        self.batch_stats_at_eval = batch_stats_at_eval
        self.weight = nn.Parameter(torch.ones(groups * features))
        self.bias = nn.Parameter(torch.zeros(groups * features))
        columns = groups * split * features
        self.register_buffer("running_mean", torch.zeros(n_steps, columns))
        self.register_buffer("running_var", torch.ones(n_steps, columns))

    def forward(self, x: Tensor, step: int) -> Tensor:  # (G, R, F)
        g, r, f = x.shape
        if self.split > 1:
            return merge_columns(self.normalise(split_columns(x, self.split), step), g,
                                 self.split)
        return self.normalise(x.transpose(0, 1).reshape(r, g * f), step).view(
            r, g, f).transpose(0, 1)

    def normalise(self, x: Tensor, step: int) -> Tensor:
        """One step's (R, G*F) messages, groups side by side in the columns (with
        ``split > 1``: (R / split, G*split*F), :func:`split_columns`)."""
        step = min(step, self.running_mean.shape[0] - 1)
        g, k = self.groups, self.split
        return _batch_norm(x, self.running_mean[step], self.running_var[step],
                           shared_affine(self.weight, g, k), shared_affine(self.bias, g, k),
                           self.training, self.batch_stats_at_eval, self.momentum, self.eps)


def gru_gates(gi: Tensor, gh: Tensor, h: Tensor | None) -> Tensor:
    """A GRU cell's new state from its input and hidden projections (PyTorch's gate
    order r, z, n; biases included), over any leading dimensions.

    ``gh`` may be the hidden bias alone (broadcast), for the zero state ``h=None``.
    One sigmoid over r and z together and ``addcmul`` for ``i_n + r * h_n`` issue 5
    element-wise kernels instead of 8, yet train at 0.97x the speed of this form here
    (their backward splits and concatenates): ``fused_gates`` in
    analysis/bench/bench_alternatives.py, docs/performance.md.
    """
    i_r, i_z, i_n = gi.chunk(3, dim=-1)
    h_r, h_z, h_n = gh.chunk(3, dim=-1)
    r = torch.sigmoid(i_r + h_r)
    z = torch.sigmoid(i_z + h_z)
    n = torch.tanh(i_n + r * h_n)
    # (1 - z) * n + z * h; a 0-d zero for h=None keeps lerp's rounding, bit for bit
    return torch.lerp(n, n.new_zeros(()) if h is None else h, z)


def gru_gates_torch7(gi: Tensor, h: Tensor | None, w_rz: Tensor, b_rz: Tensor, w_n: Tensor,
                     b_n: Tensor) -> Tensor:
    """The original code's GRU cell (code/module/GRU.lua): the reset gate acts on the
    state before the recurrent matmul, ``n = tanh(i_n + W_hn (r * h) + b_hn)``, where
    PyTorch's computes ``tanh(i_n + r * (W_hn h + b_hn))`` (:func:`gru_gates`).

    ``gi`` is the input projection (biases included, gate order r, z, n); ``w_rz`` /
    ``b_rz`` are the recurrent weights and bias of r and z, ``w_n`` / ``b_n`` those of
    the candidate.  ``h=None`` is the zero state: ``r * h = 0``, so the candidate gets
    ``b_hn`` whole (PyTorch's gets ``r * b_hn``).  GRU.lua's ``z * n + (1 - z) * h`` is
    this cell with the update gate's sign flipped, a relabelling of its weights, so
    PyTorch's interpolation is kept.
    """
    i_rz, i_n = gi.split([2 * w_n.shape[-1], w_n.shape[-1]], dim=-1)
    if h is None:
        r_and_z = torch.sigmoid(i_rz + b_rz)
        z = r_and_z.chunk(2, dim=-1)[1]
        n = torch.tanh(i_n + b_n)
        return torch.lerp(n, n.new_zeros(()), z)
    r, z = torch.sigmoid(i_rz + group_affine(b_rz, h, w_rz)).chunk(2, dim=-1)
    n = torch.tanh(i_n + group_affine(b_n, r * h, w_n))
    return torch.lerp(n, h, z)


class GroupGRUCell(nn.Module):
    """A GRU cell (PyTorch's gate order r, z, n) with per-group weights; ``variant``
    ``"torch7"`` is the original code's cell (:func:`gru_gates_torch7`)."""

    def __init__(self, groups: int, d_in: int, hidden: int, variant: str = "pytorch") -> None:
        super().__init__()
        self.hidden, self.variant = hidden, variant
        self.w_ih = _uniform((groups, d_in, 3 * hidden), hidden)
        self.w_hh = _uniform((groups, hidden, 3 * hidden), hidden)
        self.b_ih = _uniform((groups, 1, 3 * hidden), hidden)
        self.b_hh = _uniform((groups, 1, 3 * hidden), hidden)

    def forward(self, x: Tensor, h: Tensor | None) -> Tensor:
        return self.from_input_gates(group_affine(self.b_ih, x, self.w_ih), h)

    def from_input_gates(self, gi: Tensor, h: Tensor | None) -> Tensor:
        """The cell, given its input projection ``gi = b_ih + x @ w_ih`` (G, R, 3H).

        ``h=None`` is the zero state of an episode's first step: then ``h @ w_hh`` is
        zero and its matmul (forward and backward) is skipped, ~7 % of a Switch n=3
        epoch's FLOPs (docs/performance.md).
        """
        if self.variant == "torch7":
            return gru_gates_torch7(gi, h, *self.torch7_weights())
        gh = self.b_hh if h is None else group_affine(self.b_hh, h, self.w_hh)
        return gru_gates(gi, gh, h)

    def torch7_weights(self, squeeze: bool = False) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(w_rz, b_rz, w_n, b_n): the recurrent weights split for :func:`gru_gates_torch7`;
        ``squeeze`` drops the group axis (one group, :class:`CNetStepper`'s rows)."""
        two = 2 * self.hidden
        w, b = (self.w_hh.squeeze(0), self.b_hh.squeeze(0)) if squeeze else (self.w_hh,
                                                                            self.b_hh)
        return w[..., :two], b[..., :two], w[..., two:], b[..., two:]


class CNet(nn.Module):
    """The C-Net for all agents of a game; inputs and outputs are (B, n, ...) tensors."""

    def __init__(self, spec: CNetSpec) -> None:
        super().__init__()
        self.spec = spec
        g, hdim = spec.groups, spec.hidden
        # one lookup table holding every discrete input, per group
        sizes = {"action": spec.n_actions + 1, "agent": spec.n_agents}
        if spec.obs_kind == "discrete":
            sizes = {"obs": spec.obs_size, **sizes}
        if spec.own_message_input:
            sizes["own_message"] = 2**spec.message_bits + 1
        offsets, total = {}, 0
        for name, size in sizes.items():
            offsets[name] = total
            total += size
        self.lookup_offsets = offsets
        self.vocab = total
        self.lookup = nn.Parameter(torch.randn(g * total, hdim))
        require(spec.bn_eval in ("running", "batch"),
                f"bn_eval must be 'running' or 'batch', got {spec.bn_eval!r}")
        for name, allowed in (("bn_gamma_init", ("one", "uniform")),
                              ("bn_stats", ("pooled", "per-agent")),
                              ("receiver_layout", ("slot", "full")),
                              ("gru", ("pytorch", "torch7"))):
            require(getattr(spec, name) in allowed, f"{name} must be one of "
                    f"{', '.join(allowed)}, got {getattr(spec, name)!r}")
        require(spec.receiver_layout == "slot" or spec.n_agents == 2,
                "receiver_layout 'full' needs a two-agent game (each agent hears the other)")
        batch_stats, split = spec.bn_eval == "batch", spec.bn_split
        if spec.obs_kind in TASK_MLP_KINDS:
            d_img = math.prod(spec.obs_shape)
            if spec.input_bn:
                self.input_bn = GroupBatchNorm(g, d_img, batch_stats, split)
            self.task_fc1 = GroupLinear(g, d_img, hdim)
            self.task_bn = GroupBatchNorm(g, hdim, batch_stats, split)
            self.task_fc2 = GroupLinear(g, hdim, hdim)
        if spec.listens:
            if not spec.message_one_hot:
                self.msg_bn = StepBatchNorm(g, spec.message_width, spec.n_steps, batch_stats,
                                            split)
            self.msg_fc = GroupLinear(g, spec.message_width, hdim)
        self.gru1 = GroupGRUCell(g, hdim, hdim, spec.gru)
        self.gru2 = GroupGRUCell(g, hdim, hdim, spec.gru)
        self.out_fc1 = GroupLinear(g, hdim, hdim)
        self.out_fc2 = GroupLinear(g, hdim, spec.n_actions + spec.message_outputs
                                   + spec.extra_outputs)
        if spec.central_critic:  # one per run (population axis), over the n agents' features
            self.critic_fc1 = GroupLinear(spec.population, spec.n_agents * spec.extra_outputs,
                                          hdim)
            self.critic_fc2 = GroupLinear(spec.population, hdim, 1)
        self._agent_index: dict[int, Tensor] = {}
        if spec.bn_gamma_init == "uniform":  # Torch7's BatchNormalization:reset()
            with torch.no_grad():
                for module in self.modules():
                    if isinstance(module, GroupBatchNorm):
                        module.bn.weight.uniform_(0.0, 1.0)
                    elif isinstance(module, StepBatchNorm):
                        module.weight.uniform_(0.0, 1.0)
        if spec.identical_init:
            self._copy_group_zero()

    def _copy_group_zero(self) -> None:
        """Give every group group 0's initial weights (``--ns-init copy``: an identical
        start, which the original code did not use; docs/learners.md, "How -NS agents
        start").  Every parameter is group-major."""
        with torch.no_grad():
            for name, p in self.named_parameters():
                if name.startswith("critic_"):  # one critic per run, not per agent
                    continue
                rows = p.view(self.spec.groups, -1)
                rows[1:] = rows[0]

    # ----------------------------------------------------------- layout helpers
    def to_groups(self, x: Tensor) -> Tensor:
        """(B, n, ...) -> (G, R, ...): one group of B*n rows, or n groups of B rows.

        A population of S stacks its members' rows member-major ((S*B, n, ...) in):
        S groups of B*n rows, or S*n groups (member-major, then agent) of B rows.
        """
        b, n = x.shape[:2]
        s = self.spec.population
        if self.spec.share_parameters:
            return x.reshape(s, b * n // s, *x.shape[2:])
        if s == 1:
            return x.transpose(0, 1)
        return x.reshape(s, b // s, n, *x.shape[2:]).transpose(1, 2).reshape(
            s * n, b // s, *x.shape[2:])

    def from_groups(self, x: Tensor, batch_size: int) -> Tensor:
        """(G, R, ...) -> (B, n, ...), the inverse of :meth:`to_groups`."""
        if self.spec.share_parameters:  # -1: n columns, or fewer with ``agents=``
            return x.reshape(batch_size, -1, *x.shape[2:])
        s = self.spec.population
        if s == 1:
            return x.transpose(0, 1)
        n, rows = x.shape[0] // s, x.shape[1]
        return x.reshape(s, n, rows, *x.shape[2:]).transpose(1, 2).reshape(
            s * rows, n, *x.shape[2:])

    def central_value(self, features: Tensor) -> Tensor:
        """(B, n, F) every agent's critic features (the extra outputs) -> (B,) the
        centralised critic's value of each episode's step (``central_critic``)."""
        b, n, f = features.shape
        s = self.spec.population
        x = features.reshape(s, b // s, n * f)  # rows member-major: each run its own MLP
        return self.critic_fc2(F.relu(self.critic_fc1(x))).reshape(b)

    def initial_state(self, batch_size: int) -> tuple[Tensor, Tensor]:
        """Zero recurrent state: one (G, R, H) tensor per GRU layer."""
        g = self.spec.groups
        rows = batch_size * self.spec.n_agents // g
        zeros = torch.zeros(g, rows, self.spec.hidden)
        return (zeros, zeros)

    def _agents(self, batch_size: int) -> Tensor:
        index = self._agent_index.get(batch_size)
        if index is None or index.device != self.lookup.device:  # a copy moved by .to()
            index = torch.arange(self.spec.n_agents, device=self.lookup.device)
            index = self._agent_index[batch_size] = index.expand(batch_size, -1).contiguous()
        return index

    def set_bn_eval(self, mode: str) -> CNet:
        """Evaluate batch norm with ``"running"`` or ``"batch"`` statistics from now on
        (in place; the weights are unchanged).  Returns ``self``."""
        require(mode in ("running", "batch"), f"bn_eval must be 'running' or 'batch', got "
                                              f"{mode!r}")
        self.spec = dataclasses.replace(self.spec, bn_eval=mode)
        for module in self.modules():
            if isinstance(module, (GroupBatchNorm, StepBatchNorm)):
                module.batch_stats_at_eval = mode == "batch"
        return self

    def for_agent(self, agent: int) -> CNet:
        """Agent ``agent``'s network alone, to run it on (B, 1) inputs (``agents=``).

        Shared mode: every agent has the same weights, so this is ``self``.  NS mode:
        a one-group C-Net whose parameters and buffers are views of group
        ``agent``'s slices of this network's tensors (no copy: training this network
        changes it too).  Call its ``forward`` with ``agents=`` holding ``agent``.
        """
        spec = self.spec
        require(isinstance(agent, int) and 0 <= agent < spec.n_agents,
                f"agent must be in 0..{spec.n_agents - 1}, got {agent!r}")
        require(spec.population == 1, "for_agent needs one run: take a member first "
                                      "(population.member_network)")
        if spec.share_parameters:
            return self
        with torch.device("meta"):  # shapes only: no memory, no draw from the global RNG
            single = CNet(dataclasses.replace(spec, share_parameters=True))
        tensors = {**dict(self.named_parameters()), **dict(self.named_buffers())}
        for name, placeholder in single.state_dict().items():
            view = tensors[name].detach()
            # the group axis is the one dimension where the shapes differ: G*k here, k there
            for d, size in enumerate(placeholder.shape):
                if view.shape[d] != size:
                    view = view.narrow(d, agent * size, size)
                    break
            module_name, _, leaf = name.rpartition(".")
            module = single.get_submodule(module_name)
            if leaf in module._parameters:
                module._parameters[leaf] = nn.Parameter(view)
            else:
                module._buffers[leaf] = view
        return single.train(self.training)

    def message_features(self, incoming: Tensor, step: int,
                         agents: Tensor | None = None) -> Tensor:
        """MsgNet's input from the (B, k, bits) messages received: the bits as they are
        (default); with ``message_one_hot`` the one-hot of the message index (zeros at
        step 0, when nothing was sent: comm.lua's RIAL channel); with
        ``receiver_layout="full"`` agent a's (B, k, 2 * width) row holds its partner's
        message in the partner's slot (1 - a) and zeros in its own (comm.lua zeroes
        ``comm[{{}, {i}}]``), so each agent reads through its own Linear columns.
        ``agents`` (B, k) names the agent of each column (default: all, in order)."""
        spec = self.spec
        x = incoming
        if spec.message_one_hot:
            size = 2**spec.message_bits
            if step == 0:
                x = incoming.new_zeros(*incoming.shape[:-1], size)
            else:
                # a constant, not 2 ** arange: inductor's C++ wrapper (compiled.INDUCTOR_OPTIONS)
                # calls aten's int64 pow.Scalar through a shim that fails at run time
                # (multi-step RIAL, --preset original, --compile; torch 2.13)
                weights = torch.tensor([1 << k for k in range(spec.message_bits)],
                                       device=incoming.device)
                index = (incoming.round().long() * weights).sum(-1)
                x = F.one_hot(index, size).to(incoming.dtype)
        if spec.receiver_layout == "full":  # slot j of agent a: x_a if j is a's partner
            b, k, w = x.shape
            if agents is None:
                agents = self._agents(b)
            slot = F.one_hot(1 - agents, 2).to(x.dtype)  # (B, k, 2): the partner's slot
            x = (x.unsqueeze(-2) * slot.unsqueeze(-1)).reshape(b, k, 2 * w)
        return x

    # ----------------------------------------------------------------- forward
    def stepper(self) -> CNetStepper:
        """The network for the steps of one rollout (:class:`CNetStepper`)."""
        return CNetStepper(self)

    def embed_task(self, obs: Tensor) -> Tensor:
        """TaskNet of image (B, n, C, 28, 28) or vector (B, n, d) observations -> (G, R, H)."""
        x = self.to_groups(obs.flatten(2))
        if self.spec.input_bn:
            x = self.input_bn(x)
        return F.relu(self.task_fc2(F.relu(self.task_bn(self.task_fc1(x)))))

    def task_gates(self, obs: Tensor) -> Tensor:
        """TaskNet(obs) projected by the first GRU's input weights: (G, R, 3H)."""
        return group_mm(self.embed_task(obs), self.gru1.w_ih)

    def forward(
        self,
        obs: Tensor,
        incoming: Tensor,
        prev_action: Tensor,
        h: tuple[Tensor, Tensor] | None,
        prev_message: Tensor | None = None,
        task_embedding: Tensor | None = None,
        step: int = 0,
        agents: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor]]:
        """One step for every agent of every episode.

        Args:
            obs: (B, n) long (discrete) or (B, n, C, 28, 28) float (image).
            incoming: (B, n, bits) messages received this step.
            prev_action: (B, n) long, ``n_actions`` meaning "no action yet".
            h: recurrent state from :meth:`initial_state` or the previous call;
                ``None`` is the zero state (as :meth:`initial_state`, cheaper).
            prev_message: (B, n) long, own last message index (RIAL), ``2**bits`` = none.
            task_embedding: a cached :meth:`task_gates` of ``obs`` (static images).
            step: the time step (0-based), for the message batch norm's statistics.
            agents: (B, k) long, the agent of each column; default all ``n`` agents in
                order.  Shared mode only: it lets ``k < n`` agents run alone (with
                ``h`` of shape (1, B*k, H)); in NS mode use :meth:`for_agent`.

        Returns:
            q (B, n, |U|), message outputs (B, n, M), new recurrent state.
        """
        run = self.stepper()
        if task_embedding is not None:
            task_embedding = run.internal(task_embedding)
        if h is not None:
            h = (run.internal(h[0]), run.internal(h[1]))
        q, m, (h1, h2) = run(obs, incoming, prev_action, h, prev_message, task_embedding,
                             step, agents)
        return q, m, (run.external(h1), run.external(h2))


class CNetStepper:
    """A C-Net's weights prepared once for the steps of one rollout.

    What every step would otherwise recompute is computed here, once per rollout and
    inside the autograd graph (so gradients still reach every parameter): the lookup
    table projected by GRU1's input weights, with GRU1's input bias (and MsgNet's
    bias, projected) added to the agent rows, since every bag holds exactly one agent
    row; MsgNet's weight projected by GRU1's input weights; the index offsets.  With
    one group (shared parameters, one run) rows are 2-D (R, ...) and every layer a
    plain ``addmm``: the group axis and its squeeze / unsqueeze (and their backward
    nodes) are gone from the steps.  Several groups keep (G, R, ...) and ``baddbmm``.
    A Switch n=3 epoch issues 5,214 profiler events against 7,446 unprepared, and trains
    at 1/0.86 its speed (docs/performance.md).
    """

    def __init__(self, net: CNet) -> None:
        self.net, spec = net, net.spec
        g, hdim, vocab = spec.groups, spec.hidden, net.vocab
        self.flat = flat = g == 1

        def lay(p: Tensor) -> Tensor:
            return p.squeeze(0) if flat else p

        w_ih = net.gru1.w_ih
        table = group_mm(net.lookup.view(g, vocab, hdim), w_ih)  # (G, vocab, 3H)
        bias = net.gru1.b_ih
        self.w_msg = self.msg_weight = self.msg_bias = None
        if spec.listens and spec.message_relu:  # non-linear MsgNet: project its output
            self.msg_weight, self.msg_bias = lay(net.msg_fc.weight), lay(net.msg_fc.bias)
            self.w_ih1 = lay(w_ih)
        elif spec.listens:
            self.w_msg = lay(group_mm(net.msg_fc.weight, w_ih))  # (G, bits, 3H)
            bias = bias + group_mm(net.msg_fc.bias, w_ih)
        device = net.lookup.device
        agent_rows = torch.zeros(vocab, 1, device=device)
        agent_rows[net.lookup_offsets["agent"]:][:spec.n_agents] = 1.0
        self.table = (table + agent_rows * bias).view(g * vocab, -1)
        offsets = [net.lookup_offsets["action"], net.lookup_offsets["agent"]]
        if spec.obs_kind == "discrete":
            offsets.append(net.lookup_offsets["obs"])
        if spec.own_message_input:
            offsets.append(net.lookup_offsets["own_message"])
        self.offsets = torch.tensor(offsets, device=device)
        if not flat:
            self.offsets = self.offsets + (torch.arange(g, device=device) * vocab).view(g, 1, 1)
        self.torch7 = spec.gru == "torch7"
        if self.torch7:  # the recurrent weights split once per rollout, not per step
            self.gru1 = net.gru1.torch7_weights(squeeze=flat)
            self.gru2 = net.gru2.torch7_weights(squeeze=flat)
        else:
            self.gru1 = (lay(net.gru1.w_hh), lay(net.gru1.b_hh))
            self.gru2 = (lay(net.gru2.w_hh), lay(net.gru2.b_hh))
        self.gru2_in = (lay(net.gru2.w_ih), lay(net.gru2.b_ih))
        self.out1 = (lay(net.out_fc1.weight), lay(net.out_fc1.bias))
        self.out2 = (lay(net.out_fc2.weight), lay(net.out_fc2.bias))

    # layout: the network's (G, R, ...) <-> this stepper's rows
    def internal(self, x: Tensor) -> Tensor:
        """A (G, R, ...) tensor (a recurrent state, task gates) in this stepper's layout."""
        return x.squeeze(0) if self.flat else x

    def external(self, x: Tensor) -> Tensor:
        return x.unsqueeze(0) if self.flat else x

    def _rows(self, x: Tensor) -> Tensor:
        """(B, n, ...) -> this stepper's rows: (R, ...) flat, (G, R, ...) grouped."""
        return x.reshape(-1, *x.shape[2:]) if self.flat else self.net.to_groups(x)

    def _unrows(self, y: Tensor, batch_size: int) -> Tensor:
        """The inverse of :meth:`_rows`."""
        if self.flat:
            return y.view(batch_size, -1, *y.shape[1:])
        return self.net.from_groups(y, batch_size)

    def task_gates(self, obs: Tensor) -> Tensor:
        """:meth:`CNet.task_gates` in this stepper's layout."""
        return self.internal(self.net.task_gates(obs))

    def _input_gates(self, idx: Tensor, incoming_rows: Tensor | None) -> Tensor:
        """GRU1's input projection: the bag of projected lookup rows, plus MsgNet's."""
        k = idx.shape[-1]
        gi = F.embedding_bag((idx + self.offsets).reshape(-1, k), self.table, mode="sum")
        if not self.flat:
            gi = gi.view(idx.shape[0], idx.shape[1], -1)
        if incoming_rows is None:
            return gi
        if self.w_msg is not None:
            return group_affine(gi, incoming_rows, self.w_msg)  # gi + bn(m) @ W_msg
        z_msg = F.relu(group_affine(self.msg_bias, incoming_rows, self.msg_weight))
        return group_affine(gi, z_msg, self.w_ih1)

    def _columns(self, obs: Tensor, prev_action: Tensor, prev_message: Tensor | None,
                 agents: Tensor) -> Tensor:
        spec = self.net.spec
        columns = [prev_action, agents]
        if spec.obs_kind == "discrete":
            columns.append(obs)
        if spec.own_message_input:
            columns.append(prev_message)
        return torch.stack(columns, dim=-1)

    def _head(self, h2: Tensor) -> Tensor:
        hidden = F.relu(group_affine(self.out1[1], h2, self.out1[0]))
        return group_affine(self.out2[1], hidden, self.out2[0])

    def _split(self, out: Tensor) -> tuple[Tensor, Tensor]:
        n_actions = self.net.spec.n_actions
        q, m = out.split([n_actions, out.shape[-1] - n_actions], dim=-1)
        return q, m

    def __call__(self, obs: Tensor, incoming: Tensor, prev_action: Tensor,
                 h: tuple[Tensor, Tensor] | None, prev_message: Tensor | None = None,
                 task_embedding: Tensor | None = None, step: int = 0,
                 agents: Tensor | None = None) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor]]:
        """:meth:`CNet.forward`, with ``h`` and ``task_embedding`` in this stepper's
        layout (what it returned, and :meth:`task_gates`)."""
        net, spec = self.net, self.net.spec
        b = prev_action.shape[0]
        if agents is None:
            agents = net._agents(b)
        else:
            require(spec.share_parameters, "agents= needs one group of weights: use for_agent(a)")
        require(spec.bn_split == 1 or agents.shape[1] == spec.n_agents,
                "bn_stats 'per-agent' normalises every agent's rows apart: run all agents")
        incoming_rows = None
        if spec.listens:
            x = incoming
            if spec.message_one_hot or spec.receiver_layout != "slot":
                x = net.message_features(incoming, step, agents)
            width = x.shape[-1]
            if spec.message_one_hot:  # no batch norm: Linear(one-hot) as comm.lua's RIAL
                incoming_rows = x.reshape(-1, width) if self.flat else net.to_groups(x)
            elif self.flat and spec.bn_split > 1:  # (B, n * F): agents in the columns
                incoming_rows = net.msg_bn.normalise(x.reshape(b, -1), step).view(-1, width)
            elif self.flat:
                incoming_rows = net.msg_bn.normalise(x.reshape(-1, width), step)
            else:
                incoming_rows = net.msg_bn(net.to_groups(x), step)
        gi = self._input_gates(self._rows(self._columns(obs, prev_action, prev_message, agents)),
                               incoming_rows)
        if spec.obs_kind in TASK_MLP_KINDS:
            gi = gi + (self.task_gates(obs) if task_embedding is None else task_embedding)
        h1_prev, h2_prev = (None, None) if h is None else h
        gi2_weights = self.gru2_in
        if self.torch7:
            h1 = gru_gates_torch7(gi, h1_prev, *self.gru1)
            h2 = gru_gates_torch7(group_affine(gi2_weights[1], h1, gi2_weights[0]), h2_prev,
                                  *self.gru2)
        else:
            w_hh, b_hh = self.gru1
            gh1 = b_hh if h1_prev is None else group_affine(b_hh, h1_prev, w_hh)
            h1 = gru_gates(gi, gh1, h1_prev)
            w_hh, b_hh = self.gru2
            gi2 = group_affine(gi2_weights[1], h1, gi2_weights[0])
            gh2 = b_hh if h2_prev is None else group_affine(b_hh, h2_prev, w_hh)
            h2 = gru_gates(gi2, gh2, h2_prev)
        q, m = self._split(self._unrows(self._head(h2), b))
        return q, m, (h1, h2)
