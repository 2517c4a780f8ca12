"""Where a compiled epoch's ``aten::copy_`` calls come from (issue 43,
docs/performance.md "Levers tried on the compiled epoch").

    python analysis/bench/copy_calls.py [--game switch|multi-step] [--members 8]

Compiles the DIAL epoch of a population of ``--members`` runs with inductor's default
options (under today's C++ wrapper the profiler no longer sees which operation the
compiled program called), trains three epochs, profiles the fourth under
``torch.profiler`` and prints the ``aten::copy_`` calls of that epoch, counted by input
shapes and by the chain of operations that called them.  Counts, not times: they do not
depend on a quiet machine.
"""

from __future__ import annotations

import argparse
import collections

import torch
from torch.profiler import ProfilerActivity, profile

from protocolscope.config import TrainConfig
from protocolscope.training import compiled
from protocolscope.training.learner import Learner


def copy_calls(game: str, members: int) -> tuple[collections.Counter, collections.Counter]:
    """(by input shapes, by calling chain) counts of one compiled epoch's ``aten::copy_``."""
    configs = [TrainConfig(game=game, method="dial", seed=k) for k in range(members)]
    learner = Learner(configs if members > 1 else configs[0], configs[0].make_game())
    learner.compiled = compiled.compile_learner(learner, options={})
    gens = [torch.Generator().manual_seed(k) for k in range(members)]
    gens = gens if members > 1 else gens[0]
    for epoch in range(3):
        learner.train_epoch(gens, epoch)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        learner.train_epoch(gens, 3)
    shapes, callers = collections.Counter(), collections.Counter()
    for event in prof.events():
        if event.name != "aten::copy_":
            continue
        shapes[str(event.input_shapes[:2])] += 1
        chain, parent = [], event.cpu_parent
        while parent is not None and len(chain) < 2:
            chain.append("the compiled program" if parent.name.startswith("##")
                         else parent.name)
            parent = parent.cpu_parent
        callers[" < ".join(chain) or "(top level)"] += 1
    return shapes, callers


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", choices=("switch", "multi-step"), default="switch")
    parser.add_argument("--members", type=int, default=8)
    args = parser.parse_args(argv)
    if args.members < 1:
        parser.error("--members >= 1")
    torch.set_num_threads(1)
    shapes, callers = copy_calls(args.game, args.members)
    print(f"{args.game} DIAL, population of {args.members}, compiled: "
          f"{sum(shapes.values())} aten::copy_ calls in one epoch")
    print("by caller (the copy's parent < its parent):")
    for name, count in callers.most_common():
        print(f"  {count:4d}  {name}")
    print("by input shapes (destination, source):")
    for name, count in shapes.most_common(10):
        print(f"  {count:4d}  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
