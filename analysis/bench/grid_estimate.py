"""How long the paper's whole grid takes on this machine, from measured per-epoch costs
(issue 43, item 3): Figures 3a, 3b, 4a, 4b, 5 and Appendix C's sigma sweep at the paper's budgets,
every method and seed of their sweep specs, as the sweeps train them (the seeds of one
configuration as one population).

    python analysis/bench/grid_estimate.py [--epochs 10] [--specs fig3a_switch3 ...] [--compile]

For each distinct configuration (the seeds of a population together) it builds the
learner of the population, warms it up, times ``--epochs`` training epochs (one thread;
compiled where the spec says ``compile``, after the compile) and one evaluation of the
test and validation episodes, then adds up ``epochs x epoch + epochs / eval_every x
evaluation`` over the grid.  Prints each configuration, the total in core-hours and the
wall time with two workers (two cores), with the CPU (``lscpu``).  Benchmark on a quiet
machine; the figure is an estimate (the compile's own time and the checkpoints are left
out).  ``--compile`` trains every population with the compiled epoch (issue 43's "after":
``--compile`` with its kept settings, docs/performance.md) and also prints each compile's
seconds (the warm-up's time less its five epochs at the compiled rate) and their sum.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

from protocolscope.sweep.spec import load_spec
from protocolscope.training.learner import Learner
from protocolscope.training.loop import EVAL_SEED_OFFSET, VALID_SEED_OFFSET, evaluate_members

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "analysis"))  # analysis/: common.py
from common import cpu_name  # noqa: E402

OUTPUTS = ()  # the figures go to stdout
#: the paper's grid, as this project's sweep specs hold it
SPECS = ("fig3a_switch3", "fig3b_switch4", "fig4a_multistep", "fig4b_colourdigit",
         "fig5_sigma", "appc_sigma_sweep")



def populations(spec_names: list[str]) -> list[tuple[str, object, list[int]]]:
    """(spec, config of seed 0's member, seeds) for every population of the grid."""
    out = []
    for name in spec_names:
        groups: dict[str, tuple[object, list[int]]] = {}
        for run in load_spec(ROOT / "analysis" / "sweeps" / f"{name}.toml").runs:
            key = repr(dataclasses.replace(run.config, seed=0))
            groups.setdefault(key, (run.config, []))[1].append(run.config.seed)
        out += [(name, cfg, seeds) for cfg, seeds in groups.values()]
    return out


def measure(config, seeds: list[int], epochs: int) -> tuple[float, float, float]:
    """(seconds per training epoch, seconds per evaluation, seconds of the warm-up) of
    the population."""
    configs = [dataclasses.replace(config, seed=s) for s in seeds]
    game = config.make_game()
    learner = Learner(configs, game)
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    start = time.perf_counter()
    for k in range(3 if not config.compile else 5):  # warm-up (and the compile)
        learner.train_epoch(gens, k)
    warm_up = time.perf_counter() - start
    start = time.perf_counter()
    for k in range(epochs):
        learner.train_epoch(gens, 5 + k)
    per_epoch = (time.perf_counter() - start) / epochs
    start = time.perf_counter()
    evaluate_members(learner.net, learner.dru, game, config.method, config.eval_episodes,
                     [s + EVAL_SEED_OFFSET for s in seeds], "test")
    valid = config.eval_episodes if config.valid_episodes is None else config.valid_episodes
    evaluate_members(learner.net, learner.dru, game, config.method, valid,
                     [s + VALID_SEED_OFFSET for s in seeds], "train")
    return per_epoch, time.perf_counter() - start, warm_up


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=10, help="timed epochs per population")
    parser.add_argument("--specs", nargs="+", default=list(SPECS), choices=SPECS)
    parser.add_argument("--compile", action="store_true",
                        help="every population with the compiled epoch (the 'after' estimate)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"CPU: {cpu_name()}; one thread per population; {args.epochs} timed epochs each")
    total = compiles = 0.0
    by_spec: dict[str, float] = {}
    for spec, cfg, seeds in populations(args.specs):
        if args.compile:
            cfg = dataclasses.replace(cfg, compile=True)
        per_epoch, per_eval, warm_up = measure(cfg, seeds, args.epochs)
        if cfg.compile:
            compiles += max(0.0, warm_up - 5 * per_epoch)
        seconds = cfg.epochs * per_epoch + cfg.epochs / cfg.eval_every * per_eval
        total += seconds
        by_spec[spec] = by_spec.get(spec, 0.0) + seconds
        what = (f"{cfg.game} {cfg.method}{'' if cfg.share_parameters else '-NS'}"
                f" sigma {cfg.sigma:g} x{len(seeds)}" + (" compiled" if cfg.compile else ""))
        compile_text = (f"  compile {max(0.0, warm_up - 5 * per_epoch):5.1f} s"
                        if cfg.compile else "")
        print(f"{spec:18s} {what:40s} {per_epoch * 1e3:8.1f} ms/epoch  "
              f"{per_eval:6.2f} s/evaluation  {cfg.epochs:6d} epochs: {seconds / 3600:6.2f} h"
              + compile_text, flush=True)
    for spec, seconds in by_spec.items():
        print(f"{spec}: {seconds / 3600:.2f} core-hours")
    print(f"the grid: {total / 3600:.1f} core-hours, about {total / 3600 / 2:.1f} hours of "
          "wall time on two cores (two workers)")
    if compiles:
        print(f"compiles: {compiles / 60:.1f} core-minutes in all (this process's inductor "
              "cache: a population whose shapes an earlier one had compiles in seconds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
