"""What each piece of the training step buys, and the speed-ups tried and not adopted
(docs/performance.md), measured against the code as it is.

    python analysis/bench/bench_alternatives.py [--variants unprepared ...] [--epochs N]
                                          [--rounds R] [--members S] [--profile] [--cell-ops]

Each variant is the package with one piece swapped (in this process only, while its
own learner trains).  All variants and ``eager`` train Switch n=3 DIAL (B = 32, one
thread; ``--members S``: a population of S such runs) in one process, taking turns
epoch by epoch for ``--rounds`` rounds of ``--epochs`` epochs, and each one's speed
relative to ``eager`` is printed (the median of the rounds' ratios).  Variants:

* ``eager``: the package as it is.
* ``unprepared``: the rollout calls ``CNet.forward`` every step, which prepares the
  weights (folded table, squeezed weights) every step instead of once per rollout.
* ``fused_gates``: the GRU gates in 5 element-wise kernels instead of 8: one add and
  one sigmoid over r and z together, ``addcmul`` for ``i_n + r * h_n``.
* ``hand_backward``: the GRU gates as one ``autograd.Function`` whose backward is
  derived by hand (one graph node per cell and step; forward ops unchanged).
* ``fused_cpp``: ``hand_backward`` with the element-wise gate work of the forward and
  of the backward each one C++ loop (compiled on first use with
  ``torch.utils.cpp_extension.load_inline``, ``-O3 -march=native -ffast-math``; needs
  a C++ compiler).  Its exp is a polynomial (Cephes' expf) that the compiler
  vectorises; its numbers differ from the package's in the last bits (within 1e-6).

``--cell-ops`` times one GRU cell step at 96 rows and each of its ops.
``--profile`` prints the ``torch.profiler`` table (self CPU time by op) of the eager
code over 20 epochs.  Run it on a quiet machine: the variants differ by a few percent.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import statistics
import sys
import time

import torch

import protocolscope.model.cnet as cnet
from protocolscope.config import TrainConfig
from protocolscope.training.bench import alternating_medians
from protocolscope.training.learner import Learner

VARIANTS = ("eager", "unprepared", "fused_gates", "hand_backward", "fused_cpp")


def _fused_gates(gi, gh, h):
    hdim = gi.shape[-1] // 3
    gi_rz, gi_n = gi.split([2 * hdim, hdim], dim=-1)
    gh_rz, gh_n = gh.split([2 * hdim, hdim], dim=-1)
    r, z = torch.sigmoid(gi_rz + gh_rz).chunk(2, dim=-1)
    n = torch.tanh(torch.addcmul(gi_n, r, gh_n))
    return torch.lerp(n, n.new_zeros(()) if h is None else h, z)


class _Unprepared:
    """A stepper that prepares the weights afresh every step, as ``CNet.forward`` does."""

    def __init__(self, net):
        self.net = net

    def task_gates(self, obs):
        return cnet.CNetStepper(self.net).task_gates(obs)

    def __call__(self, *args, **kwargs):
        return cnet.CNetStepper(self.net)(*args, **kwargs)


def _reduce_to(grad, shape):
    """Sum a gradient over the rows a broadcast input (the bias alone) was spread over."""
    return grad if grad.shape == shape else grad.sum(dim=-2, keepdim=True).view(shape)


class _HandGRU(torch.autograd.Function):
    """GRU gates (r, z, n) from the input and hidden projections; the backward by hand."""

    @staticmethod
    def forward(ctx, gi, gh, h):
        i_r, i_z, i_n = gi.chunk(3, dim=-1)
        h_r, h_z, h_n = gh.chunk(3, dim=-1)
        r = torch.sigmoid(i_r + h_r)
        z = torch.sigmoid(i_z + h_z)
        n = torch.tanh(i_n + r * h_n)
        ctx.gh_shape, ctx.first = gh.shape, h is None
        ctx.save_for_backward(r, z, n, h_n, *(() if h is None else (h,)))
        return torch.lerp(n, n.new_zeros(()) if h is None else h, z)

    @staticmethod
    def backward(ctx, d_new):
        r, z, n, h_n, *rest = ctx.saved_tensors
        dn = d_new * (1 - z)
        dz = d_new * -n if ctx.first else d_new * (rest[0] - n)
        da_n = torch.ops.aten.tanh_backward(dn, n)
        da_r = torch.ops.aten.sigmoid_backward(da_n * h_n, r)
        da_z = torch.ops.aten.sigmoid_backward(dz, z)
        d_gi = torch.cat((da_r, da_z, da_n), dim=-1)
        d_gh = _reduce_to(torch.cat((da_r, da_z, da_n * r), dim=-1), ctx.gh_shape)
        return d_gi, d_gh, None if ctx.first else d_new * z


_FUSED_SOURCE = r"""
#include <torch/extension.h>
#include <cmath>
#include <cstdint>
#include <cstring>

// exp(x) as Cephes' expf: x = k ln2 + r, a degree-6 polynomial in r, 2^k from the
// exponent bits.  Plain arithmetic only, so that the compiler vectorises the loops
// that call it (std::exp is a scalar libm call).
static inline float fast_exp(float x) {
  x = std::fmin(std::fmax(x, -87.0f), 88.0f);
  const float k = std::floor(x * 1.44269504088896341f + 0.5f);
  const float r = x - k * 0.693359375f + k * 2.12194440e-4f;
  float y = 1.9875691500e-4f;
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(k) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof scale);
  return y * scale;
}
static inline float fast_sigmoid(float x) { return 1.0f / (1.0f + fast_exp(-x)); }
static inline float fast_tanh(float x) { return 1.0f - 2.0f / (1.0f + fast_exp(2.0f * x)); }

// gi (N, 3H), gh (G, Rg, 3H) with Rg in {1, N/G} (1: the bias alone, h = 0), h (N, H) or
// empty; returns new h (N, H) and r, z, n (N, 3H)
std::vector<torch::Tensor> gru_forward(torch::Tensor gi, torch::Tensor gh, torch::Tensor h,
                                       int64_t groups) {
  const int64_t n_rows = gi.size(0), H = gi.size(1) / 3, Rg = gh.size(1);
  const int64_t rows_per_group = n_rows / groups;
  auto out = torch::empty({n_rows, H}, gi.options());
  auto rzn = torch::empty({n_rows, 3 * H}, gi.options());
  const float* pgi = gi.data_ptr<float>(); const float* pgh = gh.data_ptr<float>();
  if (h.numel() == 0) h = torch::zeros({n_rows, H}, gi.options());  // no branch in the loop
  const float* ph = h.data_ptr<float>();
  float* po = out.data_ptr<float>(); float* ps = rzn.data_ptr<float>();
  for (int64_t i = 0; i < n_rows; ++i) {
    const int64_t g = i / rows_per_group;
    const float* __restrict__ a = pgi + i * 3 * H;
    const float* __restrict__ b = pgh + (Rg == 1 ? g : i) * 3 * H;
    const float* __restrict__ hr = ph + i * H;
    float* __restrict__ sv = ps + i * 3 * H;
    float* __restrict__ orow = po + i * H;
#pragma GCC ivdep
    for (int64_t j = 0; j < H; ++j) {
      const float r = fast_sigmoid(a[j] + b[j]);
      const float z = fast_sigmoid(a[H + j] + b[H + j]);
      const float nn = fast_tanh(a[2 * H + j] + r * b[2 * H + j]);
      orow[j] = nn + z * (hr[j] - nn);
      sv[j] = r; sv[H + j] = z; sv[2 * H + j] = nn;
    }
  }
  return {out, rzn};
}

// the gradients of gi, gh (per row) and the direct part of h's
std::vector<torch::Tensor> gru_backward(torch::Tensor d_new, torch::Tensor rzn,
                                        torch::Tensor gh, torch::Tensor h, int64_t groups) {
  const int64_t n_rows = d_new.size(0), H = d_new.size(1), Rg = gh.size(1);
  const int64_t rows_per_group = n_rows / groups;
  auto d_gi = torch::empty({n_rows, 3 * H}, d_new.options());
  auto d_gh = torch::empty({n_rows, 3 * H}, d_new.options());
  auto d_h = torch::empty({n_rows, H}, d_new.options());
  const float* pd = d_new.data_ptr<float>(); const float* ps = rzn.data_ptr<float>();
  const float* pgh = gh.data_ptr<float>();
  if (h.numel() == 0) h = torch::zeros({n_rows, H}, d_new.options());
  const float* ph = h.data_ptr<float>();
  float* pgi = d_gi.data_ptr<float>(); float* pgg = d_gh.data_ptr<float>();
  float* pdh = d_h.data_ptr<float>();
  for (int64_t i = 0; i < n_rows; ++i) {
    const int64_t g = i / rows_per_group;
    const float* __restrict__ sv = ps + i * 3 * H;
    const float* __restrict__ b = pgh + (Rg == 1 ? g : i) * 3 * H;
    const float* __restrict__ hr = ph + i * H;
    const float* __restrict__ dr = pd + i * H;
    float* __restrict__ gi_row = pgi + i * 3 * H;
    float* __restrict__ gh_row = pgg + i * 3 * H;
    float* __restrict__ dh_row = pdh + i * H;
#pragma GCC ivdep
    for (int64_t j = 0; j < H; ++j) {
      const float d = dr[j], r = sv[j], z = sv[H + j], nn = sv[2 * H + j];
      const float hp = hr[j];
      const float da_n = d * (1.f - z) * (1.f - nn * nn);
      const float da_r = da_n * b[2 * H + j] * r * (1.f - r);
      const float da_z = d * (hp - nn) * z * (1.f - z);
      gi_row[j] = da_r; gi_row[H + j] = da_z; gi_row[2 * H + j] = da_n;
      gh_row[j] = da_r; gh_row[H + j] = da_z; gh_row[2 * H + j] = da_n * r;
      dh_row[j] = d * z;
    }
  }
  return {d_gi, d_gh, d_h};
}
"""
_fused = []


def _fused_module():
    if not _fused:
        from torch.utils.cpp_extension import load_inline

        _fused.append(load_inline(
            "protocolscope_fused_gru_v3", cpp_sources=_FUSED_SOURCE,
            functions=["gru_forward", "gru_backward"], extra_cflags=["-O3", "-march=native",
                                                                     "-ffast-math"]))
    return _fused[0]


class _FusedGRU(torch.autograd.Function):
    """:class:`_HandGRU` with the element-wise work of each direction in one C++ loop."""

    @staticmethod
    def forward(ctx, gi, gh, h):
        three_h = gi.shape[-1]
        groups = 1 if gi.dim() == 2 else gi.shape[0]
        gh3 = gh.reshape(groups, -1, three_h).contiguous()
        flat_h = torch.empty(0) if h is None else h.reshape(-1, three_h // 3).contiguous()
        new, rzn = _fused_module().gru_forward(gi.reshape(-1, three_h).contiguous(), gh3,
                                               flat_h, groups)
        ctx.groups, ctx.gh_shape = groups, gh.shape
        ctx.save_for_backward(rzn, gh3, flat_h)
        return new.view(*gi.shape[:-1], -1)

    @staticmethod
    def backward(ctx, d_new):
        rzn, gh3, flat_h = ctx.saved_tensors
        d_gi, d_gh, d_h = _fused_module().gru_backward(
            d_new.reshape(-1, d_new.shape[-1]).contiguous(), rzn, gh3, flat_h, ctx.groups)
        shape = (*d_new.shape[:-1], -1)
        d_gh = _reduce_to(d_gh.view(shape), ctx.gh_shape)
        return d_gi.view(shape), d_gh, None if flat_h.numel() == 0 else d_h.view(shape)


@contextlib.contextmanager
def _patched(variant: str):
    """The package with ``variant`` swapped in, restored on exit."""
    saved = (cnet.CNet.stepper, cnet.gru_gates)
    if variant == "unprepared":
        cnet.CNet.stepper = lambda self: _Unprepared(self)
    elif variant == "fused_gates":
        cnet.gru_gates = _fused_gates
    elif variant == "hand_backward":
        cnet.gru_gates = _HandGRU.apply
    elif variant == "fused_cpp":
        _fused_module()
        cnet.gru_gates = _FusedGRU.apply
    try:
        yield
    finally:
        cnet.CNet.stepper, cnet.gru_gates = saved


def time_variants(variants: list[str], epochs: int, members: int = 1,
                  rounds: int = 5) -> dict[str, list[float]]:
    """Each variant's own learner (same seed), all in this process, taking turns epoch
    by epoch (:func:`protocolscope.training.bench.alternating_medians`); prints each variant's
    median ms per epoch and its speed relative to ``eager`` (median of the rounds)."""
    torch.set_num_threads(1)
    cfg = TrainConfig(game="switch", method="dial")
    game = cfg.make_game()
    steps = {}
    for variant in dict.fromkeys(["eager", *variants]):
        torch.manual_seed(0)
        if members > 1:  # a population: S runs in one network (docs/population.md)
            learner = Learner(
                [dataclasses.replace(cfg, seed=k) for k in range(members)], game)
            gens = [torch.Generator().manual_seed(k) for k in range(members)]
        else:
            learner, gens = Learner(cfg, game), torch.Generator().manual_seed(0)

        def step(variant=variant, learner=learner, gens=gens):
            with _patched(variant):
                loss = learner.train_epoch(gens)[0]
            float(loss.sum())

        steps[variant] = step
    times = alternating_medians(steps, rounds, epochs)
    what = f"a population of {members}" if members > 1 else "one run"
    print(f"Switch n=3 DIAL, B=32, {what}, one thread; {rounds} rounds of {epochs} epochs "
          "taken in turns (ratios only: name the CPU beside them)")
    for variant, secs in times.items():
        speed = [e / v for e, v in zip(times["eager"], secs, strict=True)]
        print(f"{variant:>16}: {statistics.median(speed):5.2f}x the speed of eager "
              f"(rounds: {' '.join(f'{x:.2f}' for x in speed)})")
    return times


def profile(epochs: int = 20) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    torch.set_num_threads(1)
    cfg = TrainConfig(game="switch", method="dial")
    learner = Learner(cfg, cfg.make_game())
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        learner.train_epoch(gen)
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(epochs):
            learner.train_epoch(gen)
    table = prof.key_averages()
    print(table.table(sort_by="self_cpu_time_total", row_limit=30))
    print(f"ops per epoch: {sum(e.count for e in table) / epochs:.0f}")


def cell_ops(rows: int = 96, hidden: int = 128, repeats: int = 2000) -> None:
    """Microseconds of one GRU cell step at ``rows`` rows and of its parts (no autograd)."""
    torch.set_num_threads(1)
    cell = cnet.GroupGRUCell(1, hidden, hidden)
    gi, h = torch.randn(1, rows, 3 * hidden), torch.randn(1, rows, hidden)
    a = torch.randn(rows, hidden)
    parts = {
        "whole cell (from_input_gates)": lambda: cell.from_input_gates(gi, h),
        f"addmm ({rows} x {hidden}) @ ({hidden} x {3 * hidden})":
            lambda: torch.addmm(cell.b_hh[0], h[0], cell.w_hh[0]),
        "addcmul": lambda: torch.addcmul(a, a, a),
        "sigmoid": lambda: torch.sigmoid(a),
        "tanh": lambda: torch.tanh(a),
        "add": lambda: a + a,
        "lerp": lambda: torch.lerp(a, a, a),
        "chunk(3)": lambda: gi.chunk(3, dim=-1),
    }
    with torch.no_grad():
        for name, fn in parts.items():
            for _ in range(repeats // 10):
                fn()
            t0 = time.perf_counter()
            for _ in range(repeats):
                fn()
            print(f"{name:>36}: {1e6 * (time.perf_counter() - t0) / repeats:7.1f} us")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--epochs", type=int, default=20,
                        help="timed epochs per variant and round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--members", type=int, default=1,
                        help="time a population of this many runs instead of one run")
    parser.add_argument("--profile", action="store_true", help="profile the eager code")
    parser.add_argument("--cell-ops", action="store_true",
                        help="time one GRU cell step and its ops at 96 rows")
    args = parser.parse_args()
    if args.epochs < 1 or args.members < 1 or args.rounds < 1:
        parser.error("--epochs, --rounds and --members must be >= 1")
    if args.profile:
        profile()
        return 0
    if args.cell_ops:
        cell_ops()
        return 0
    time_variants(args.variants, args.epochs, args.members, args.rounds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
