"""``protocolscope bench``: how fast training runs, against the machine's FLOP bound.

For each setting it trains for a few warm-up epochs, then times ``repeats`` epochs
and reports the median milliseconds per epoch, episodes per second, the peak
resident memory of the process so far, the matmul FLOPs of one epoch counted from
the network's shapes, and the ratio of the measured time to the *FLOP-bound* time:
the FLOPs divided by the rate that a plain ``addmm`` of the network's main shape
(B*n x H x 3H) reaches on this machine, measured in the same run.

FLOPs of one epoch (multiply-add = 2 FLOPs), for R = B*n rows and hidden size H::

    per network forward step:  GRU1 2R*H*3H  +  GRU2 2*(2R*H*3H)  +  2R*H*H  +  2R*H*(|U|+M)
    one epoch:                 T * (3 * online forward + 1 * target forward)

(backward costs twice the forward; image games add the TaskNet once per episode).
"""

from __future__ import annotations

import json
import resource
import statistics
import time
from dataclasses import asdict, dataclass
from typing import Any

import torch

from protocolscope.algorithms import get_channel
from protocolscope.config import TrainConfig
from protocolscope.training.learner import Learner


@dataclass
class BenchRow:
    game: str
    method: str
    share_parameters: bool
    n_agents: int
    n_steps: int
    batch_size: int
    threads: int
    ms_per_epoch: float
    episodes_per_s: float
    peak_rss_mb: float
    gflop_per_epoch: float
    flop_bound_ms: float
    ratio_to_bound: float
    matmul_gflops: float  # the addmm rate the bound is computed from
    compiled_ms_per_epoch: float | None = None  # with --compile (TrainConfig.compile)
    compiled_ratio_to_bound: float | None = None
    compile_s: float | None = None  # its first epoch less an eager one


def epoch_flops(config: TrainConfig) -> float:
    """Matmul FLOPs of one training epoch, from the network's shapes."""
    game = config.make_game()
    rows, h = config.batch_size * game.n_agents, config.hidden
    out = game.n_actions + get_channel(config.method, game.message_bits).message_outputs
    recurrent = 2 * (2 * rows * h * 3 * h)  # h @ w_hh of both GRU layers
    step = recurrent + 2 * rows * h * 3 * h + 2 * rows * h * h + 2 * rows * h * out
    per_episode = 0.0
    if game.obs_kind == "image":
        d_img = 1
        for d in game.obs_shape:
            d_img *= d
        per_episode = 2 * rows * (d_img * h + h * h + h * 3 * h)
    # 3x online (fwd + bwd) + 1x target; the first step starts from h = 0 and skips the
    # recurrent matmuls (cnet.GroupGRUCell)
    return 4.0 * (game.n_steps * step - recurrent + per_episode)


def matmul_rate(rows: int, hidden: int, repeats: int = 200) -> float:
    """FLOP/s of ``addmm`` (rows x H) @ (H x 3H) on this machine, now."""
    a, b, c = torch.randn(rows, hidden), torch.randn(hidden, 3 * hidden), torch.randn(3 * hidden)
    for _ in range(20):
        torch.addmm(c, a, b)
    t0 = time.perf_counter()
    for _ in range(repeats):
        torch.addmm(c, a, b)
    return 2 * rows * hidden * 3 * hidden * repeats / (time.perf_counter() - t0)


def _epoch_step(learner: Learner, gen: torch.Generator):
    def step() -> None:
        float(learner.train_epoch(gen)[0])  # the epoch is done when its loss exists
    return step


def bench_config(config: TrainConfig, warmup: int = 5, repeats: int = 20,
                 compile: bool = False) -> BenchRow:
    """Time ``repeats`` training epochs of ``config`` after ``warmup`` epochs; with
    ``compile``, the compiled epoch beside it, the two taking turns epoch by epoch."""
    import dataclasses

    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    game = config.make_game()
    learner = Learner(dataclasses.replace(config, compile=False), game)
    eager = _epoch_step(learner, torch.Generator().manual_seed(config.seed))
    compiled_ms = compiled_ratio = compile_s = None
    if compile:
        t0 = time.perf_counter()
        eager()
        eager_s = time.perf_counter() - t0
        fast = _epoch_step(Learner(dataclasses.replace(config, compile=True), game),
                           torch.Generator().manual_seed(config.seed))
        t0 = time.perf_counter()
        fast()  # records the draws, traces and compiles
        compile_s = time.perf_counter() - t0 - eager_s
        times = alternating_medians({"eager": eager, "compiled": fast}, 1, repeats, warmup)
        ms, compiled_ms = 1000 * times["eager"][0], 1000 * times["compiled"][0]
    else:
        ms = 1000 * median_epoch_seconds(eager, warmup, repeats)
    flops = epoch_flops(config)
    rate = matmul_rate(config.batch_size * game.n_agents, config.hidden)
    bound_ms = 1000 * flops / rate
    if compiled_ms is not None:
        compiled_ratio = compiled_ms / bound_ms
    return BenchRow(
        game=config.game, method=config.method, share_parameters=config.share_parameters,
        n_agents=game.n_agents, n_steps=game.n_steps, batch_size=config.batch_size,
        threads=config.threads, ms_per_epoch=ms, episodes_per_s=config.batch_size / ms * 1000,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        gflop_per_epoch=flops / 1e9, flop_bound_ms=bound_ms, ratio_to_bound=ms / bound_ms,
        matmul_gflops=rate / 1e9, compiled_ms_per_epoch=compiled_ms,
        compiled_ratio_to_bound=compiled_ratio, compile_s=compile_s,
    )


def peak_matmul_rate(size: int = 512, tries: int = 5, repeats: int = 10) -> float:
    """FLOP/s of the best of ``tries`` timings of ``size``^3 matmuls: the machine's
    matmul peak, robust to a noisy neighbour (a slow try is simply not the best)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(tries):
        t0 = time.perf_counter()
        for _ in range(repeats):
            torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * size**3 * repeats / best


@dataclass
class PopulationRow:
    game: str
    n_agents: int
    members: int
    ms_per_epoch: float  # one epoch of every member
    run_epochs_per_s: float  # members * epochs per second
    speedup: float  # over one single run (Learner) at a time, measured in the same run
    gflop_per_epoch: float  # all members
    flop_bound_ms: float  # at the peak matmul rate
    ratio_to_bound: float
    peak_gflops: float
    compiled_ms_per_epoch: float | None = None  # with --compile
    compiled_speedup: float | None = None  # compiled population over eager single runs
    compile_s: float | None = None


def median_epoch_seconds(step, warmup: int, repeats: int) -> float:
    """Median wall seconds of ``repeats`` calls of ``step`` after ``warmup`` calls."""
    for _ in range(warmup):
        step()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def alternating_medians(steps: dict[str, Any], rounds: int, epochs: int,
                        warmup: int = 3) -> dict[str, list[float]]:
    """Per round, each step's median seconds per call: ``rounds`` rounds of ``epochs``
    turns in which every step runs once.  Taking turns call by call keeps a machine
    whose speed drifts within seconds (this one's does) from favouring one step; the
    ratio of two steps is best read as the median of the rounds' ratios."""
    for step in steps.values():
        for _ in range(warmup):
            step()
    times: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(rounds):
        this_round: dict[str, list[float]] = {name: [] for name in steps}
        for _ in range(epochs):
            for name, step in steps.items():
                t0 = time.perf_counter()
                step()
                this_round[name].append(time.perf_counter() - t0)
        for name, values in this_round.items():
            times[name].append(statistics.median(values))
    return times


def bench_population(config: TrainConfig, sizes=(1, 2, 4, 8, 16), warmup: int = 3,
                     repeats: int = 10, rounds: int = 3,
                     compile: bool = False) -> list[PopulationRow]:
    """Throughput of populations of ``sizes`` members of ``config`` (seeds 0..S-1),
    against today's single run and the FLOP bound, all measured in this call.

    Each size is timed in ``rounds`` rounds of ``repeats`` epochs in which the single
    run and the population take turns epoch by epoch (:func:`alternating_medians`);
    the speedup is the median of the rounds' ratios.  With ``compile`` the compiled
    population takes its turn too, and its speedup is over the same eager single run.
    """
    import dataclasses


    torch.set_num_threads(config.threads)
    game = config.make_game()
    torch.manual_seed(config.seed)
    single = Learner(config, game)
    gen = torch.Generator().manual_seed(config.seed)

    def single_epoch() -> None:
        float(single.train_epoch(gen)[0])

    peak = peak_matmul_rate()
    rows = []
    for s in sizes:
        pop = Learner([dataclasses.replace(config, seed=k) for k in range(s)], game)
        gens = [torch.Generator().manual_seed(k) for k in range(s)]
        steps = {"single": single_epoch,
                 "population": lambda pop=pop, gens=gens: float(pop.train_epoch(gens)[0][0])}
        compile_s = None
        if compile:
            fast = Learner([dataclasses.replace(config, seed=k, compile=True)
                            for k in range(s)], game)
            fast_gens = [torch.Generator().manual_seed(k) for k in range(s)]
            t0 = time.perf_counter()
            steps["population"]()
            eager_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            float(fast.train_epoch(fast_gens)[0][0])  # records, traces, compiles
            compile_s = time.perf_counter() - t0 - eager_s
            steps["compiled"] = lambda fast=fast, g=fast_gens: float(fast.train_epoch(g)[0][0])
        times = alternating_medians(steps, rounds, repeats, warmup)

        def speedup(name: str, s: int = s, times: dict = times) -> float:
            return statistics.median(s * one / sec for one, sec in
                                     zip(times["single"], times[name], strict=True))

        sec = statistics.median(times["population"])
        flops = s * epoch_flops(config)
        rows.append(PopulationRow(
            game=config.game, n_agents=game.n_agents, members=s, ms_per_epoch=1000 * sec,
            run_epochs_per_s=s / sec, speedup=speedup("population"),
            gflop_per_epoch=flops / 1e9, flop_bound_ms=1000 * flops / peak,
            ratio_to_bound=sec * peak / flops, peak_gflops=peak / 1e9,
            compiled_ms_per_epoch=1000 * statistics.median(times["compiled"]) if compile
            else None,
            compiled_speedup=speedup("compiled") if compile else None, compile_s=compile_s))
    return rows


def population_suite(quick: bool = False) -> list[TrainConfig]:
    """Switch n=3, Switch n=4 and Multi-Step DIAL (``quick``: one tiny setting)."""
    if quick:
        return [TrainConfig(game="switch", hidden=16, batch_size=4)]
    return [TrainConfig(game="switch", n_agents=3), TrainConfig(game="switch", n_agents=4),
            TrainConfig(game="multi-step")]


def default_suite(quick: bool = False) -> dict[str, list[TrainConfig]]:
    """The settings ``protocolscope bench`` runs (``quick``: one tiny setting each)."""
    if quick:
        tiny = dict(hidden=16, batch_size=4)
        return {"methods": [TrainConfig(game="switch", method="dial", **tiny)],
                "agents": [TrainConfig(game="switch", n_agents=3, **tiny)],
                "batch": [TrainConfig(game="switch", batch_size=8, hidden=16)]}
    methods = [
        TrainConfig(game=g, method=m, share_parameters=s)
        for g in ("switch", "colour-digit", "multi-step", "parity")
        for m in ("dial", "rial", "nocomm")
        for s in (True, False)
    ]
    agents = [TrainConfig(game="switch", n_agents=n) for n in (3, 4, 6, 8)]
    batch = [TrainConfig(game="switch", batch_size=b) for b in (32, 128, 512)]
    return {"methods": methods, "agents": agents, "batch": batch}


def run_bench(quick: bool = False, threads: int = 1, warmup: int = 5,
              repeats: int = 20, sections: tuple[str, ...] | None = None,
              compile: bool = False) -> dict[str, Any]:
    """Every section (``sections``: only these; "population" is :func:`bench_population`;
    ``compile``: every row timed compiled too)."""
    suite = default_suite(quick)
    wanted = sections or (*suite, "population")
    out: dict[str, Any] = {"threads": threads, "torch": torch.__version__, "sections": {},
                           "compile": compile}
    for section, configs in suite.items():
        if section not in wanted:
            continue
        rows = []
        for cfg in configs:
            cfg.threads = threads
            rows.append(asdict(bench_config(cfg, warmup=warmup, repeats=repeats,
                                            compile=compile)))
        out["sections"][section] = rows
    if "population" in wanted:
        sizes = (1, 2) if quick else (1, 2, 4, 8, 16)
        rows = []
        for cfg in population_suite(quick):
            cfg.threads = threads
            rows += [asdict(r) for r in bench_population(
                cfg, sizes, warmup=warmup, repeats=max(2, repeats // 2),
                rounds=1 if quick else 3, compile=compile)]
        out["population"] = rows
    return out


def _cell(value: float | None, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:>{width}.{digits}f}"


def format_table(result: dict[str, Any]) -> str:
    """The sections as text; the compiled columns (``cms/ep``, its ``cratio`` to the same
    bound, the compile seconds ``comp s``) are ``-`` when the run was not ``--compile``."""
    lines = []
    head = (f"{'game':>12} {'method':>6} {'share':>5} {'n':>2} {'T':>3} {'B':>4} "
            f"{'ms/ep':>8} {'ep/s':>8} {'GFLOP':>6} {'bound':>7} {'ratio':>5} {'GF/s':>5} "
            f"{'RSS MB':>7} {'cms/ep':>8} {'cratio':>6} {'comp s':>6}")
    for section, rows in result["sections"].items():
        lines += [f"== {section} (threads={result['threads']})", head]
        for r in rows:
            lines.append(
                f"{r['game']:>12} {r['method']:>6} {str(r['share_parameters'])[0]:>5} "
                f"{r['n_agents']:>2} {r['n_steps']:>3} {r['batch_size']:>4} "
                f"{r['ms_per_epoch']:>8.2f} {r['episodes_per_s']:>8.0f} "
                f"{r['gflop_per_epoch']:>6.2f} {r['flop_bound_ms']:>7.2f} "
                f"{r['ratio_to_bound']:>5.2f} {r['matmul_gflops']:>5.1f} {r['peak_rss_mb']:>7.0f} "
                f"{_cell(r.get('compiled_ms_per_epoch'), 8, 2)} "
                f"{_cell(r.get('compiled_ratio_to_bound'), 6, 2)} "
                f"{_cell(r.get('compile_s'), 6, 0)}")
    if result.get("population"):
        lines += [f"== population (threads={result['threads']}; speedup: over one single run "
                  "at a time; bound: the FLOPs at the best 512^3 matmul rate; c: compiled)",
                  f"{'game':>12} {'n':>2} {'S':>3} {'ms/ep':>8} {'runs*ep/s':>9} "
                  f"{'speedup':>7} {'bound':>7} {'ratio':>5} {'GF/s':>5} {'cms/ep':>8} "
                  f"{'cspeedup':>8} {'comp s':>6}"]
        for r in result["population"]:
            lines.append(
                f"{r['game']:>12} {r['n_agents']:>2} {r['members']:>3} "
                f"{r['ms_per_epoch']:>8.2f} {r['run_epochs_per_s']:>9.1f} {r['speedup']:>7.2f} "
                f"{r['flop_bound_ms']:>7.2f} {r['ratio_to_bound']:>5.2f} {r['peak_gflops']:>5.1f} "
                f"{_cell(r.get('compiled_ms_per_epoch'), 8, 2)} "
                f"{_cell(r.get('compiled_speedup'), 8, 2)} {_cell(r.get('compile_s'), 6, 0)}")
    return "\n".join(lines)


def write_json(result: dict[str, Any], path: str) -> None:
    from protocolscope.runs.storage import atomic_write_text

    atomic_write_text(path, json.dumps(result, indent=2) + "\n")
