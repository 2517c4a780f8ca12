"""The compiled epoch (``--compile``) against the eager one, the plain baseline and the
FLOP bound, all timed in one process (issue 27's targets, docs/performance.md).

    python analysis/bench/bench_compiled.py [--game switch|multi-step] [--members 8]
                                      [--epochs 10] [--rounds 5] [--profile]
                                      [--backend inductor] [--method dial|ppo|...]

Times, one thread, in alternating rounds (:func:`protocolscope.training.bench.alternating_medians`):
the eager single run, the compiled single run, the plain ``nn.GRU`` baseline of
``analysis/bench/bench_plain.py`` (Switch only), and populations of ``--members`` runs, eager and
compiled.  It prints each compile's seconds (the first epoch, less one eager epoch) and
the break-even epoch count, then every ratio as the median over rounds of the rounds'
ratios, and each step's time against the FLOP bound (the epoch's matmul FLOPs at the
best 512^3 matmul rate).  ``--profile`` prints, for eager and compiled at S = 1 and
S = ``--members``, where an epoch's time goes (:func:`breakdown`).  Run it on a quiet
machine and name the CPU (``lscpu``) beside what it prints.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from protocolscope.config import TrainConfig  # noqa: E402
from protocolscope.training import compiled as compiled_module  # noqa: E402
from protocolscope.training.bench import alternating_medians, epoch_flops, peak_matmul_rate  # noqa: E402
from protocolscope.training.learner import Learner  # noqa: E402

#: profiler events that are matrix products (their self time is the "matmul" share)
MATMUL = re.compile(r"aten::(mm|addmm|bmm|baddbmm|addmv|mv|matmul|linear)$|mkldnn|_mkl")
#: events that only make views or metadata: dispatch and bookkeeping, no arithmetic
METADATA = re.compile(r"aten::(view|_unsafe_view|reshape|as_strided|expand|select|slice|t|"
                      r"transpose|unsqueeze|squeeze|permute|alias|detach|empty|empty_like|"
                      r"empty_strided|resize_|lift_fresh|unbind|split|chunk|narrow|"
                      r"set_|_reshape_alias|numpy_T|result_type|item|_local_scalar_dense)$")

#: the compiled program's own Python: the generated wrapper that calls its kernels, the
#: guard check, AOTAutograd's runtime wrappers (dispatch, in the compiled epoch)
WRAPPERS = re.compile(r"^## Call CompiledFxGraph|TorchDynamo Cache Lookup|AOTDispatcher|"
                      r"^CompiledFunction|^Torch-Compiled Region")


def _learner(config: TrainConfig, members: int, compile_: bool) -> tuple[Learner, object]:
    configs = [dataclasses.replace(config, seed=k, compile=compile_) for k in range(members)]
    learner = Learner(configs if members > 1 else configs[0], config.make_game())
    gens = [torch.Generator().manual_seed(k) for k in range(members)]
    return learner, (gens if members > 1 else gens[0])


def _step(learner: Learner, gens) -> float:
    losses, _ = learner.train_epoch(gens)
    return float(losses.reshape(-1)[0])


def breakdown(step, epochs: int) -> dict[str, float]:
    """Where ``epochs`` calls of ``step`` spend their wall time, in percent.

    matmul: the self time of matrix products; elementwise: of every other kernel (aten
    operations and the compiled program's fused C++ kernels, which inductor names when
    ``cpp.enable_kernel_profile`` is set); dispatch: of the operations that only make
    views or metadata and of the compiled program's Python wrappers; other: the wall
    time that no operation accounts for (Python, the autograd engine's scheduling, the
    optimiser's loop, the profiler itself).
    """
    from torch.profiler import ProfilerActivity, profile

    for _ in range(2):
        step()
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(epochs):
            step()
    wall_us = 1e6 * (time.perf_counter() - t0)
    shares = {"matmul": 0.0, "elementwise": 0.0, "dispatch": 0.0}
    for event in prof.key_averages():
        name, us = event.key, event.self_cpu_time_total
        if MATMUL.search(name):
            shares["matmul"] += us
        elif METADATA.search(name) or WRAPPERS.search(name):
            shares["dispatch"] += us
        elif name.startswith("aten::") or "cpp_fused" in name:
            shares["elementwise"] += us
        else:  # record_function ranges (optimiser, compiled region wrappers): not kernels
            continue
    shares["other"] = max(0.0, wall_us - sum(shares.values()))
    total = sum(shares.values())
    out = {k: 100 * v / total for k, v in shares.items()}
    out["ms_per_epoch"] = wall_us / 1000 / epochs
    out["events_per_epoch"] = sum(e.count for e in prof.key_averages()) / epochs
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", choices=("switch", "multi-step"), default="switch")
    parser.add_argument("--agents", type=int, default=3, help="Switch's n")
    parser.add_argument("--method", default="dial",
                        help="learning rule (dial; ppo and its kin compile their replays "
                             "and steps, compiled.CompiledSteps)")
    parser.add_argument("--members", type=int, default=8, help="population size (0: none)")
    parser.add_argument("--epochs", type=int, default=10, help="timed epochs per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--profile", action="store_true",
                        help="where the time goes, eager and compiled, S = 1 and --members")
    parser.add_argument("--backend", default="inductor",
                        help="torch.compile's backend (aot_eager: the capture alone, a check)")
    args = parser.parse_args(argv)
    if args.epochs < 1 or args.rounds < 1 or args.members < 0 or args.members == 1:
        parser.error("--epochs >= 1, --rounds >= 1, --members 0 or >= 2")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    compiled_module.BACKEND = args.backend
    if args.profile:  # name the fused kernels in the profile (before anything compiles)
        from torch._inductor import config as inductor_config

        inductor_config.cpp.enable_kernel_profile = True
    config = (TrainConfig(game="switch", n_agents=args.agents, method=args.method)
              if args.game == "switch" else TrainConfig(game="multi-step", method=args.method))
    label = f"{args.game}" + (f" n={args.agents}" if args.game == "switch" else "")
    steps, compile_s, eager_s = {}, {}, {}
    sizes = (1,) + ((args.members,) if args.members else ())
    for s in sizes:
        for compiled in (False, True):
            learner, gens = _learner(config, s, compiled)
            name = f"{'compiled' if compiled else 'eager'} S={s}"
            t0 = time.perf_counter()
            _step(learner, gens)  # eager: warm; compiled: records, traces, compiles
            first = time.perf_counter() - t0
            if compiled:
                compile_s[name] = first - eager_s[f"eager S={s}"]
            else:
                eager_s[name] = first
            steps[name] = lambda learner=learner, gens=gens: _step(learner, gens)
    if args.game == "switch" and args.method == "dial":
        import bench_plain

        plain = bench_plain.PlainLearner(config)
        g_plain = torch.Generator().manual_seed(0)
        steps["plain S=1"] = lambda: float(plain.train_epoch(g_plain))
    if args.profile:
        print(f"{label} {args.method}, B={config.batch_size}, one thread: percent of an "
              "epoch's wall time (the profiler's own cost inflates 'other')")
        print(f"{'':>14} {'ms/epoch':>9} {'events':>7} {'matmul':>7} {'elementwise':>11} "
              f"{'dispatch':>8} {'other':>6}")
        for name, step in steps.items():
            b = breakdown(step, args.epochs)
            print(f"{name:>14} {b['ms_per_epoch']:>9.1f} {b['events_per_epoch']:>7.0f} "
                  f"{b['matmul']:>7.1f} {b['elementwise']:>11.1f} {b['dispatch']:>8.1f} "
                  f"{b['other']:>6.1f}")
        return 0
    times = alternating_medians(steps, args.rounds, args.epochs, warmup=2)
    peak = peak_matmul_rate()
    flops = epoch_flops(config)

    def ratio(num: str, den: str, scale: float = 1.0) -> str:
        ratios = [scale * a / b for a, b in zip(times[num], times[den], strict=True)]
        return (f"{statistics.median(ratios):.2f}x (rounds: "
                + " ".join(f"{r:.2f}" for r in ratios) + ")")

    print(f"{label} {args.method}, B={config.batch_size}, T={config.make_game().n_steps}, "
          "one thread, "
          f"{args.rounds} alternating rounds of {args.epochs} epochs (ratios only: name the "
          "CPU beside them)")
    for name, sec in compile_s.items():
        s = int(name.split("=")[1])
        saved = statistics.median(times[f"eager S={s}"]) - statistics.median(times[name])
        even = f"{sec / saved:.0f} epochs" if saved > 0 else "never"
        print(f"  compile, {name}: {sec:.1f} s (first epoch less an eager one); "
              f"break-even after {even}")
    print(f"  compiled against eager, single run: {ratio('eager S=1', 'compiled S=1')}")
    if "plain S=1" in times:
        print(f"  eager against the plain nn.GRU baseline: {ratio('plain S=1', 'eager S=1')}")
        print(f"  compiled against the plain nn.GRU baseline: "
              f"{ratio('plain S=1', 'compiled S=1')}")
    if args.members:
        m = args.members
        print(f"  eager population of {m} against {m} eager single runs: "
              f"{ratio('eager S=1', f'eager S={m}', m)} the throughput")
        print(f"  compiled population of {m} against {m} eager single runs: "
              f"{ratio('eager S=1', f'compiled S={m}', m)} the throughput")
        print(f"  compiled population of {m} against the eager one: "
              f"{ratio(f'eager S={m}', f'compiled S={m}')}")
    for name, values in times.items():
        if args.method not in ("dial", "rial"):  # epoch_flops counts a Q-learner's epoch
            print(f"  {name:>14}: {1000 * statistics.median(values):8.2f} ms/epoch")
            continue
        s = int(name.split("=")[1])
        bound = s * flops / peak
        print(f"  {name:>14}: {1000 * statistics.median(values):8.2f} ms/epoch, "
              f"{statistics.median(values) / bound:.2f}x the FLOP bound "
              f"({1000 * bound:.2f} ms at {peak / 1e9:.1f} GFLOP/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
