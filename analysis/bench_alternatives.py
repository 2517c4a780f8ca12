"""The speed-ups tried and not adopted (docs/performance.md), measured against the code as it is.

    python analysis/bench_alternatives.py [--variants eager compile ...] [--epochs N] [--profile]
                                          [--cell-ops]

Each variant patches one piece of the C-Net in this process only, then times
``--epochs`` training epochs of Switch n=3 DIAL (B = 32, one thread) after 3 warm-up
epochs and prints the median milliseconds per epoch.  Variants:

* ``eager``: the package as it is.
* ``manual_bn``: the message batch norm written out by hand, running statistics
  updated outside autograd (what ``torch.compile`` needs; eager, for comparison).
* ``compile``: ``manual_bn`` plus ``torch.compile`` of the online and target C-Nets'
  forward; also prints the time of the first (compiling) epochs.
* ``fused_rz``: one sigmoid over the GRU's r and z gates instead of two.
* ``matmul``: ``torch.matmul`` instead of ``addmm`` + ``squeeze`` in shared mode.
* ``hand_backward``: the GRU cell as one ``autograd.Function`` whose backward is
  derived by hand (one graph node per cell and step instead of ~12; forward ops
  unchanged, so outputs are bit-identical).

``--cell-ops`` times one GRU cell step at 96 rows and each of its ops.
``--profile`` prints the ``torch.profiler`` table (self CPU time by op) of the eager
code over 20 epochs.  Run it on a quiet machine: the variants differ by a few percent.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

import protocolscope.cnet as cnet
from protocolscope.config import TrainConfig
from protocolscope.learner import Learner

VARIANTS = ("eager", "manual_bn", "compile", "fused_rz", "matmul", "hand_backward")


def _manual_batch_norm(self, x, step):
    g, r, f = x.shape
    step = min(step, self.running_mean.shape[0] - 1)
    flat = x.transpose(0, 1).reshape(r, g * f)
    if self.training:
        mean, var = flat.mean(0), flat.var(0, unbiased=False)
        with torch.no_grad():
            self.running_mean[step].lerp_(mean.detach(), self.momentum)
            self.running_var[step].lerp_(flat.var(0, unbiased=True).detach(), self.momentum)
    else:
        mean, var = self.running_mean[step], self.running_var[step]
    y = (flat - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias
    return y.view(r, g, f).transpose(0, 1)


def _fused_rz(self, gi, h):
    gh = self.b_hh if h is None else cnet.group_affine(self.b_hh, h, self.w_hh)
    hidden = self.hidden
    r, z = torch.sigmoid(gi[..., : 2 * hidden] + gh[..., : 2 * hidden]).chunk(2, dim=-1)
    n = torch.tanh(torch.addcmul(gi[..., 2 * hidden:], r, gh[..., 2 * hidden:]))
    return torch.lerp(n, n.new_zeros(()) if h is None else h, z)


def _matmul_affine(bias, x, weight):
    if x.shape[0] == 1:
        return torch.matmul(x, weight) + bias
    return torch.baddbmm(bias, x, weight)


class _HandGRU(torch.autograd.Function):
    """GRU cell (gates r, z, n) from its input gates ``gi``; the backward by hand."""

    @staticmethod
    def forward(ctx, gi, h, w_hh, b_hh):
        gh = b_hh if h is None else cnet.group_affine(b_hh, h, w_hh)
        i_r, i_z, i_n = gi.chunk(3, dim=-1)
        h_r, h_z, h_n = gh.chunk(3, dim=-1)
        r = torch.sigmoid(i_r + h_r)
        z = torch.sigmoid(i_z + h_z)
        n = torch.tanh(i_n + r * h_n)
        ctx.first = h is None
        ctx.save_for_backward(r, z, n, h_n, *(() if h is None else (h, w_hh)))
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
        d_gh = torch.cat((da_r, da_z, da_n * r), dim=-1)
        d_b = d_gh.sum(dim=-2, keepdim=True)
        if ctx.first:
            return d_gi, None, None, d_b
        h, w_hh = rest
        d_h = torch.baddbmm(d_new * z, d_gh, w_hh.transpose(1, 2))
        return d_gi, d_h, torch.bmm(h.transpose(1, 2), d_gh), d_b


def _hand_backward(self, gi, h):
    return _HandGRU.apply(gi, h, self.w_hh, self.b_hh)


def _patch(variant: str) -> None:
    if variant in ("manual_bn", "compile"):
        cnet.StepBatchNorm.forward = _manual_batch_norm
    elif variant == "fused_rz":
        cnet.GroupGRUCell.from_input_gates = _fused_rz
    elif variant == "matmul":
        cnet.group_affine = _matmul_affine
    elif variant == "hand_backward":
        cnet.GroupGRUCell.from_input_gates = _hand_backward


def time_variant(variant: str, epochs: int) -> None:
    torch.set_num_threads(1)
    _patch(variant)
    cfg = TrainConfig(game="switch", method="dial")
    game = cfg.make_game()
    torch.manual_seed(0)
    learner = Learner(cfg, game)
    if variant == "compile":
        import torch._dynamo as dynamo

        dynamo.config.cache_size_limit = 64  # one graph per step and grad mode
        for net in (learner.net, learner.target):
            net.forward = torch.compile(net.forward, dynamic=False)
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    for _ in range(3):
        learner.train_epoch(gen)
    warm = time.perf_counter() - t0
    times = []
    for _ in range(epochs):
        t0 = time.perf_counter()
        loss, _ = learner.train_epoch(gen)
        float(loss)
        times.append(time.perf_counter() - t0)
    print(f"{variant:>10}: {1000 * statistics.median(times):6.1f} ms/epoch "
          f"(3 warm-up epochs: {warm:.1f} s)")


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
    parser.add_argument("--epochs", type=int, default=40, help="timed epochs per variant")
    parser.add_argument("--profile", action="store_true", help="profile the eager code")
    parser.add_argument("--cell-ops", action="store_true",
                        help="time one GRU cell step and its ops at 96 rows")
    args = parser.parse_args()
    if args.epochs < 1:
        parser.error("--epochs must be >= 1")
    if args.profile:
        profile()
        return 0
    if args.cell_ops:
        cell_ops()
        return 0
    # every variant patches the package, so each runs in a fresh interpreter
    import subprocess

    for variant in args.variants:
        here = str(Path(__file__).resolve().parent)
        code = (f"import sys; sys.path.insert(0, {here!r}); "
                f"import bench_alternatives as b; b.time_variant({variant!r}, {args.epochs})")
        done = subprocess.run([sys.executable, "-c", code], check=False)
        if done.returncode != 0:
            print(f"{variant}: failed (exit {done.returncode})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
