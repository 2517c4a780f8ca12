"""In how many seeds of each cell of a sweep a protocol formed (issue 42, item 3).

    python analysis/paper/formed_cells.py runs/fig4_cd8 [--episodes 1000]

Groups the sweep's finished runs by their name without the seed (``..._s<seed>``), and
prints per cell the fraction whose final checkpoint passes
:func:`protocolscope.analysis.causal.protocol_formed` (the shuffle ablation's drop, one-sided
paired t-test at p < 0.01, on ``--episodes`` held-out episodes of seed 0), with the
drops.  A run without a checkpoint (unfinished) is left out and counted.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from protocolscope import load_checkpoint
from protocolscope.analysis.causal import protocol_formed
from protocolscope.runs.rundir import CHECKPOINT_FILE, read_curve

_SEED = re.compile(r"_s(\d+)$")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep", type=Path, help="a sweep's output directory")
    parser.add_argument("--episodes", type=int, default=1000)
    args = parser.parse_args(argv)
    cells: dict[str, list[Path]] = {}
    for run in sorted(p for p in args.sweep.iterdir() if p.is_dir()):
        match = _SEED.search(run.name)
        if match:
            cells.setdefault(run.name[:match.start()], []).append(run)
    print("| cell | formed | drops (normalised) | last evaluation (mean over seeds) | unfinished |")
    print("|---|---|---|---|---|")
    for cell, runs in cells.items():
        done, drops, finals, formed = [], [], [], 0
        for run in runs:
            curve = read_curve(run) if (run / "metrics.csv").is_file() else {}
            config_epochs = None
            try:
                checkpoint = load_checkpoint(run / CHECKPOINT_FILE)
                config_epochs = checkpoint.config.epochs
            except Exception:  # noqa: BLE001  (no or a half-written checkpoint)
                continue
            if checkpoint.epoch != config_epochs:
                continue
            test = protocol_formed(checkpoint, n_episodes=args.episodes, seed=0)
            done.append(run)
            formed += test.formed
            drops.append(test.drop)
            finals.append(float(curve["test_normalised"][-1]) if curve else float("nan"))
        if not done:
            print(f"| {cell} | - | - | - | {len(runs)} |")
            continue
        mean = sum(finals) / len(finals)
        print(f"| {cell} | {formed} of {len(done)} | {min(drops):.2f} to {max(drops):.2f} | "
              f"{mean:.3f} | {len(runs) - len(done)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
