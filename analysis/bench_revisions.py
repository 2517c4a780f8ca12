"""Training speed of this checkout against another revision, taking turns.

    python analysis/bench_revisions.py --base fdc7f62 --rounds 5

Checks ``--base`` out into a temporary git worktree, then alternates short subprocesses
(one thread each) that train Switch n = 3 DIAL with this checkout's package and with
the base's: a single run, and a population of ``--members`` (default 8).  Each
subprocess warms up, then times ``--epochs`` epochs; the ratio of a round is base time
over this checkout's time (above 1: this checkout is faster).  Prints every round and
the median ratio per setting, with the CPU (``lscpu``).  Benchmark on a quiet machine:
a second process on the cores distorts every figure.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUTPUTS = ()  # the figures go to stdout

#: one timing, run in a subprocess with the package of one revision first on the path
SNIPPET = r"""
import dataclasses, sys, time, torch
from protocolscope.config import TrainConfig
from protocolscope.learner import Learner
members, epochs = int(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(1)
cfg = TrainConfig(game="switch", method="dial", n_agents=3)
game = cfg.make_game()
if members == 1:
    torch.manual_seed(0)
    learner, gens = Learner(cfg, game), torch.Generator().manual_seed(0)
else:
    try:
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


def _cpu() -> str:
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    except OSError:
        return "unknown CPU"
    return next((line.split(":", 1)[1].strip() for line in text.splitlines()
                 if line.startswith("Model name")), "unknown CPU")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the revision to compare with")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--members", type=int, default=8)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach",
                        str(base), args.base], check=True)
        try:
            print(f"CPU: {_cpu()}; base {args.base} against this checkout; one thread")
            for members in (1, args.members):
                ratios = []
                for k in range(args.rounds):
                    old = _time(base, members, args.epochs)
                    new = _time(ROOT, members, args.epochs)
                    ratios.append(old / new)
                    print(f"S={members} round {k + 1}: base {old * 1e3:.1f} ms/epoch, "
                          f"this {new * 1e3:.1f} ms/epoch, ratio {old / new:.3f}", flush=True)
                print(f"S={members}: median ratio base/this {statistics.median(ratios):.3f} "
                      f"over {args.rounds} rounds")
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(base)], check=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
