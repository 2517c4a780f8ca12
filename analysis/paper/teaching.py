"""Teaching fresh receivers the shipped protocols (issue 42; docs/teaching.md).

    python analysis/paper/teaching.py                 # every case below, then the table
    python analysis/paper/teaching.py --only switch3_dial lewis_dial

For each case, :func:`protocolscope.teach` freezes the runs' senders and trains fresh
receivers with the run's own learning rule, beside the per-episode shuffled and the silent
baselines (several runs of one config side by side, as one population).  Prints each
case's table and one summary line per run and condition; writes the curves to
``analysis/results/teach_<case>.csv`` (run, condition, epoch, normalised reward, own).
Deterministic on one kind of CPU (the fresh receivers start from ``--seed + k``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import RESULTS, TRAINED, cpu_name

from protocolscope import load_checkpoint, teach
from protocolscope.runs.storage import atomic_write_text

#: case -> (shipped runs taught side by side, epochs, epochs between evaluations)
CASES = {
    "switch3_dial": (["switch3_dialseeds", "switch3_dialseeds_s1", "switch3_dialseeds_s2",
                      "switch3_dialseeds_s3"], 300, 10),
    "switch3_dialns": (["switch3_dialns"], 300, 10),
    "switch3_rial": (["switch3_rial"], 300, 10),
    "switch3_rialns": (["switch3_rialns"], 300, 10),
    "switch3_gumbel": (["switch3_gumbel"], 300, 10),
    "switch3_pg": (["switch3_pg"], 300, 10),
    "lewis_dial": (["lewis_dial"], 200, 10),
    "multistep_dial": (["multistep_dial", "multistep_dial_s1"], 1000, 50),
    "colourdigit_dial": (["colourdigit_dial"], 1000, 50),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=sorted(CASES), help="these cases only")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    print(f"CPU: {cpu_name()}")
    summary = []
    for case in args.only or CASES:
        runs, epochs, every = CASES[case]
        checkpoints = [load_checkpoint(TRAINED / r / "checkpoint.pt") for r in runs]
        result = teach(checkpoints, epochs, names=runs, eval_every=every,
                       episodes=args.episodes, seed=args.seed)
        print(f"\n== {case}: protocolscope teach {' '.join('trained/' + r for r in runs)} "
              f"--epochs {epochs} --eval-every {every} --episodes {args.episodes}")
        print(result.to_text())
        if not args.no_write:
            atomic_write_text(RESULTS / f"teach_{case}.csv", result.to_csv())
        to = result.epochs_to(0.9)
        for k, name in enumerate(result.names):
            cells = [f"{result.final[k, c]:.3f} ({'-' if to[k, c] != to[k, c] else int(to[k, c])})"
                     for c in range(len(result.conditions))]
            summary.append([case, name, f"{result.own[k]:.3f}", *cells])
    print("\nfinal normalised reward (first epoch at 0.9 x own) per condition:")
    print("| case | run | own | " + " | ".join(("protocol", "shuffled", "nocomm")) + " |")
    print("|---|---|---|---|---|---|")
    for row in summary:
        print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
