"""Levers on the compiled epoch, each measured alone against today's compiled epoch, all in
one process (issue 43, docs/performance.md "Levers tried on the compiled epoch").

    python analysis/bench/compiled_levers.py [--game switch|multi-step] [--members 8]
                                             [--epochs 10] [--rounds 3]
                                             [--lever NAME ...]

A lever is a set of inductor options (``torch.compile(options=...)``, through
:data:`protocolscope.training.compiled.INDUCTOR_OPTIONS`'s hook): ``cpp_wrapper`` (the
generated wrapper that calls the kernels in C++, not Python), ``max_autotune`` (inductor's
C++ GEMM templates tried against ATen's matmuls, the faster kept per shape) and ``both``;
or a change of the traced program: ``bias_after_bmm`` (today's options, with every
population layer's ``baddbmm(bias, x, W)`` written as ``bmm(x, W) + bias``, so that the
bias joins the next fused kernel instead of being copied into the output group by group;
it swaps ``cnet.group_affine`` around each of its own calls, so both programs live in one
process).
For each lever and for ``default`` (inductor's own defaults; ``--compile`` keeps ``cpp_wrapper``) it
compiles a single run and a population of ``--members``, prints each compile's seconds, then
times every compiled step, the eager single run and (Switch) the plain ``nn.GRU`` baseline
in alternating rounds (:func:`protocolscope.training.bench.alternating_medians`), and
prints, as medians over rounds: each step against the FLOP bound, each lever against
``default``, the single runs against the plain baseline and the populations against
``--members`` eager single runs. It also checks that each lever's losses equal the eager
epoch's within ``tests/test_compiled.py``'s tolerance. Run it on a quiet machine and name
the CPU (``lscpu``) beside what it prints.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from protocolscope.config import TrainConfig  # noqa: E402
from protocolscope.model import cnet  # noqa: E402
from protocolscope.training import compiled as compiled_module  # noqa: E402
from protocolscope.training.bench import alternating_medians, epoch_flops, peak_matmul_rate  # noqa: E402
from protocolscope.training.compiled import CompiledEpoch  # noqa: E402
from protocolscope.training.learner import Learner  # noqa: E402

LEVERS = {
    "default": {},
    "bias_after_bmm": {"cpp_wrapper": True},
    "cpp_wrapper": {"cpp_wrapper": True},
    "max_autotune": {"max_autotune": True, "max_autotune_gemm_backends": "CPP,ATEN"},
    "both": {"cpp_wrapper": True, "max_autotune": True,
             "max_autotune_gemm_backends": "CPP,ATEN"},
}


_GROUP_AFFINE = cnet.group_affine


def _bias_after_bmm(bias, x, weight):
    """``cnet.group_affine`` with the bias added after a plain ``bmm`` (groups > 1)."""
    if x.dim() == 2 or x.shape[0] == 1:
        return _GROUP_AFFINE(bias, x, weight)
    return torch.bmm(x, weight) + bias


#: levers that change the traced program: the group_affine each one traces and runs with
PATCHES = {"bias_after_bmm": _bias_after_bmm}


def _learner(config: TrainConfig, members: int, options: dict | None):
    configs = [dataclasses.replace(config, seed=k, compile=False) for k in range(members)]
    learner = Learner(configs if members > 1 else configs[0], config.make_game())
    if options is not None:
        learner.compiled = CompiledEpoch(learner, options=options)
    gens = [torch.Generator().manual_seed(k) for k in range(members)]
    return learner, (gens if members > 1 else gens[0])


def _step(learner: Learner, gens, lever: str = "default") -> float:
    # dynamo guards each learner's compiled epoch on the group_affine it traced, so the
    # right one is put back before every call
    cnet.group_affine = PATCHES.get(lever, _GROUP_AFFINE)
    losses, _ = learner.train_epoch(gens)
    return float(losses.reshape(-1)[0])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", choices=("switch", "multi-step"), default="switch")
    parser.add_argument("--members", type=int, default=8, help="population size (0: none)")
    parser.add_argument("--epochs", type=int, default=10, help="timed epochs per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--lever", action="append", choices=sorted(LEVERS),
                        help="levers to time beside default (repeatable; default: all)")
    parser.add_argument("--backend", default="inductor",
                        help="torch.compile's backend (aot_eager ignores the levers: a check "
                             "of this script)")
    args = parser.parse_args(argv)
    if args.epochs < 1 or args.rounds < 1 or args.members < 0 or args.members == 1:
        parser.error("--epochs >= 1, --rounds >= 1, --members 0 or >= 2")
    torch.set_num_threads(1)
    torch._dynamo.config.cache_size_limit = 64  # one compile per lever and size
    compiled_module.BACKEND = args.backend
    levers = ["default"] + [k for k in (args.lever or LEVERS) if k != "default"]
    config = (TrainConfig(game="switch") if args.game == "switch"
              else TrainConfig(game="multi-step"))
    sizes = (1,) + ((args.members,) if args.members else ())
    steps, compile_s, checks = {}, {}, {}
    for s in sizes:
        eager, gens = _learner(config, s, None)
        t0 = time.perf_counter()
        reference = _step(eager, gens)
        eager_first = time.perf_counter() - t0
        if s == 1:
            steps["eager S=1"] = lambda learner=eager, gens=gens: _step(learner, gens)
        for lever in levers:
            cnet.group_affine = PATCHES.get(lever, _GROUP_AFFINE)
            learner, gens = _learner(config, s, LEVERS[lever])
            t0 = time.perf_counter()
            loss = _step(learner, gens, lever)
            compile_s[f"{lever} S={s}"] = time.perf_counter() - t0 - eager_first
            checks[f"{lever} S={s}"] = abs(loss - reference) <= 1e-6 + 1e-5 * abs(reference)
            steps[f"{lever} S={s}"] = (lambda learner=learner, gens=gens, lever=lever:
                                       _step(learner, gens, lever))
    if args.game == "switch":
        import bench_plain

        plain = bench_plain.PlainLearner(config)
        g_plain = torch.Generator().manual_seed(0)
        steps["plain S=1"] = lambda: float(plain.train_epoch(g_plain))
    times = alternating_medians(steps, args.rounds, args.epochs, warmup=2)
    peak, flops = peak_matmul_rate(), epoch_flops(config)

    def ratio(num: str, den: str, scale: float = 1.0) -> str:
        ratios = [scale * a / b for a, b in zip(times[num], times[den], strict=True)]
        return (f"{statistics.median(ratios):.2f}x (rounds: "
                + " ".join(f"{r:.2f}" for r in ratios) + ")")

    print(f"{args.game} DIAL, B={config.batch_size}, one thread, {args.rounds} alternating "
          f"rounds of {args.epochs} epochs (ratios only: name the CPU beside them)")
    for name, sec in compile_s.items():
        print(f"  compile {name}: {sec:.1f} s; first loss within tolerance of eager: "
              f"{checks[name]}")
    for name, values in times.items():
        s = int(name.split("=")[1])
        bound = s * flops / peak
        print(f"  {name:>18}: {1000 * statistics.median(values):8.2f} ms/epoch, "
              f"{statistics.median(values) / bound:.2f}x the FLOP bound")
    for lever in levers:
        for s in sizes:
            if lever != "default":
                print(f"  {lever} against default, S={s}: speed "
                      f"{ratio(f'default S={s}', f'{lever} S={s}')}")
            if lever in PATCHES and f"cpp_wrapper S={s}" in times:
                print(f"  {lever} against cpp_wrapper (today's --compile), S={s}: speed "
                      f"{ratio(f'cpp_wrapper S={s}', f'{lever} S={s}')}")
        if "plain S=1" in times:
            print(f"  {lever} single run against the plain baseline: "
                  f"{ratio('plain S=1', f'{lever} S=1')}")
        if args.members:
            m = args.members
            print(f"  {lever} population of {m} against {m} eager single runs: "
                  f"{ratio('eager S=1', f'{lever} S={m}', m)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
