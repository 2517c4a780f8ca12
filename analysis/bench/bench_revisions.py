"""Training speed of this checkout against another revision, taking turns.

    python analysis/bench/bench_revisions.py --base fdc7f62 --rounds 5

Checks ``--base`` out into a temporary git worktree, then alternates short subprocesses
(one thread each) that train Switch n = 3 DIAL with this checkout's package and with
the base's: a single run, and a population of ``--members`` (default 8).  Each
subprocess warms up, then times ``--epochs`` epochs; the ratio of a round is base time
over this checkout's time (above 1: this checkout is faster).  Prints every round and
the median ratio per setting, with the CPU (``lscpu``).  Benchmark on a quiet machine:
a second process on the cores distorts every figure.

``--in-process`` times both revisions in one process instead: the base's package is
copied as ``protocolscope_base`` (its imports renamed) so both import side by side, and
each round trains ``--epochs`` epochs of one, then of the other, alternating which goes
first.  Subprocesses start fresh each time, so a round measures the machine of that
moment; in one process both learners see the same machine state, which resolves
differences of a few percent.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "analysis"))  # analysis/: common.py
from common import base_worktree, cpu_name  # noqa: E402

OUTPUTS = ()  # the figures go to stdout

#: one timing, run in a subprocess with the package of one revision first on the path
SNIPPET = r"""
import dataclasses, sys, time, torch
from protocolscope.config import TrainConfig
try:  # 0.2.0's layout, then 0.1.0's
    from protocolscope.training.learner import Learner
except ImportError:
    from protocolscope.learner import Learner
members, epochs = int(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(1)
cfg = TrainConfig(game="switch", method="dial", n_agents=3)
game = cfg.make_game()
if members == 1:
    torch.manual_seed(0)
    learner, gens = Learner(cfg, game), torch.Generator().manual_seed(0)
else:
    try:  # a revision older than the one learner for any number of runs
        from protocolscope.population import PopulationLearner as Many
    except ImportError:
        Many = Learner
    configs = [dataclasses.replace(cfg, seed=k) for k in range(members)]
    learner = Many(configs, game)
    gens = [torch.Generator().manual_seed(k) for k in range(members)]
for _ in range(10):
    learner.train_epoch(gens)
start = time.perf_counter()
for _ in range(epochs):
    learner.train_epoch(gens)
print((time.perf_counter() - start) / epochs)
"""


def _time(tree: Path, members: int, epochs: int) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", SNIPPET, str(members), str(epochs)],
                         env=env, capture_output=True, text=True, check=True, cwd=tree)
    return float(out.stdout.strip().splitlines()[-1])


def _copy_renamed(tree: Path, dest: Path) -> None:
    """Copy ``tree``'s package to ``dest/protocolscope_base``, its imports renamed."""
    shutil.copytree(tree / "protocolscope", dest / "protocolscope_base")
    pattern = re.compile(r"\bprotocolscope(?=\.|\s+import|\s*$|\s*,)", re.MULTILINE)
    for path in (dest / "protocolscope_base").rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        lines = [pattern.sub("protocolscope_base", line)
                 if re.match(r"\s*(from|import)\s", line) or "import_module" in line
                 else line for line in text.splitlines(keepends=True)]
        path.write_text("".join(lines), encoding="utf-8")


def _learner(package: str, members: int):
    """A Switch n = 3 DIAL learner of ``members`` runs from ``package``, its streams."""
    import dataclasses
    import importlib

    import torch

    config = importlib.import_module(f"{package}.config")
    try:  # 0.2.0's layout, then 0.1.0's
        learner_mod = importlib.import_module(f"{package}.training.learner")
    except ImportError:
        learner_mod = importlib.import_module(f"{package}.learner")
    cfg = config.TrainConfig(game="switch", method="dial", n_agents=3)
    game = cfg.make_game()
    if members == 1:
        torch.manual_seed(0)
        return learner_mod.Learner(cfg, game), torch.Generator().manual_seed(0)
    try:
        many = importlib.import_module(f"{package}.population").PopulationLearner
    except (ImportError, AttributeError):
        many = learner_mod.Learner
    configs = [dataclasses.replace(cfg, seed=k) for k in range(members)]
    return many(configs, game), [torch.Generator().manual_seed(k) for k in range(members)]


def _in_process(base: Path, members: int, rounds: int, epochs: int) -> list[float]:
    """Per round, base seconds over this checkout's, trained alternately in one process."""
    import time

    import torch

    torch.set_num_threads(1)
    pair = {"base": _learner("protocolscope_base", members),
            "this": _learner("protocolscope", members)}
    for learner, gens in pair.values():  # warm-up
        for _ in range(10):
            learner.train_epoch(gens)
    ratios = []
    for k in range(rounds):
        seconds = {}
        for name in (("base", "this") if k % 2 == 0 else ("this", "base")):
            learner, gens = pair[name]
            start = time.perf_counter()
            for _ in range(epochs):
                learner.train_epoch(gens)
            seconds[name] = (time.perf_counter() - start) / epochs
        ratios.append(seconds["base"] / seconds["this"])
        print(f"S={members} round {k + 1}: base {seconds['base'] * 1e3:.1f} ms/epoch, "
              f"this {seconds['this'] * 1e3:.1f} ms/epoch, ratio {ratios[-1]:.3f}",
              flush=True)
    return ratios



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the revision to compare with")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--members", type=int, default=8)
    parser.add_argument("--in-process", action="store_true",
                        help="time both revisions in one process, alternating")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp, base_worktree(args.base, tmp) as base:
        how = "in one process" if args.in_process else "in subprocesses"
        print(f"CPU: {cpu_name()}; base {args.base} against this checkout; one thread, "
              f"alternating {how}")
        if args.in_process:
            _copy_renamed(base, Path(tmp))
            sys.path.insert(0, tmp)
        for members in (1, args.members):
            ratios = []
            if args.in_process:
                ratios = _in_process(base, members, args.rounds, args.epochs)
            for k in range(0 if args.in_process else args.rounds):
                old = _time(base, members, args.epochs)
                new = _time(ROOT, members, args.epochs)
                ratios.append(old / new)
                print(f"S={members} round {k + 1}: base {old * 1e3:.1f} ms/epoch, "
                      f"this {new * 1e3:.1f} ms/epoch, ratio {old / new:.3f}", flush=True)
            print(f"S={members}: median ratio base/this {statistics.median(ratios):.3f} "
                  f"over {args.rounds} rounds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
