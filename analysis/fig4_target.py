"""Does the original code's target network decide Figure 4?  The table of
docs/results.md ("Why the MNIST results differ", the target network), from the curves
of analysis/sweeps/fig4_target.toml.

    python analysis/fig4_target.py --collect runs/fig4_target
    python analysis/fig4_target.py [--at 20000]

``--collect DIR`` copies each run's ``metrics.csv`` (finished or not) to
``analysis/results/fig4t_<run>.csv``; without flags the table is reprinted from those
committed curves.  Per game, method and cell: the seeds, the epochs every seed has
reached (the curves are cut there), the final test reward (the mean of the last five
evaluations; mean +- sample std over the seeds, ddof = 1, and each seed's), how many
seeds ever reached 0.9 and the median first epoch of those.
"""

from __future__ import annotations

import argparse
import csv
import re
import shutil
import statistics
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
PREFIX = "fig4t_"
CELLS = {("initial", "255"): "(b) defaults + --target-bn initial --pixel-scale 255",
         ("batch", "1"): "(a) today's defaults"}
NAME = re.compile(r"fig4t_(?P<game>[a-z-]+)_(?P<method>[a-z]+)_tbn(?P<tbn>[a-z]+)"
                  r"_px(?P<px>[0-9.]+)_s(?P<seed>\d+)")
OUTPUTS = ()  # the table goes to stdout; --collect writes analysis/results/fig4t_*.csv


def _curve(path: Path) -> list[dict[str, float]]:
    with open(path, encoding="utf-8") as fh:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(fh)]


def collect(sweep: Path) -> int:
    runs = sorted(p for p in sweep.glob("*_tbn*") if (p / "metrics.csv").is_file())
    if not runs:
        print(f"fig4_target: error: no run with a metrics.csv in {sweep}", file=sys.stderr)
        return 2
    for run in runs:
        shutil.copyfile(run / "metrics.csv", RESULTS / f"{PREFIX}{run.name}.csv")
    print(f"collected {len(runs)} curves into {RESULTS}")
    return 0


def table(at: int | None = None) -> int:
    groups: dict[tuple[str, str, str, str], dict[int, list[dict[str, float]]]] = {}
    for path in sorted(RESULTS.glob(f"{PREFIX}*.csv")):
        m = NAME.fullmatch(path.stem)
        if m is None:
            continue
        rows = _curve(path)
        if rows:
            key = (m["game"], m["method"], m["tbn"], m["px"])
            groups.setdefault(key, {})[int(m["seed"])] = rows
    if not groups:
        print(f"fig4_target: error: no curves {RESULTS}/{PREFIX}*.csv (run --collect)",
              file=sys.stderr)
        return 2
    print("| game | method | cell | seeds | epochs | final (mean +- std) | per seed "
          "| reach 0.9 | median epoch to 0.9 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (game, method, tbn, px), seeds in sorted(groups.items(), key=lambda kv: (
            kv[0][0] != "multi-step", kv[0][2] != "initial", kv[0][1])):
        budget = min(int(rows[-1]["epoch"]) for rows in seeds.values())
        budget = budget if at is None else min(budget, at)
        finals, reached = [], []
        for _, rows in sorted(seeds.items()):
            cut = [r for r in rows if r["epoch"] <= budget]
            finals.append(statistics.mean(r["test_normalised"] for r in cut[-5:]))
            first = next((r["epoch"] for r in cut if r["test_normalised"] >= 0.9), None)
            if first is not None:
                reached.append(first)
        spread = f" +- {statistics.stdev(finals):.3f}" if len(finals) > 1 else ""
        cell = CELLS.get((tbn, px), f"target_bn {tbn}, pixel_scale {px}")
        median = f"{statistics.median(reached):.0f}" if reached else "-"
        print(f"| {game} | {method} | {cell} | {len(seeds)} | {budget} "
              f"| {statistics.mean(finals):.3f}{spread} "
              f"| {' / '.join(f'{f:.2f}' for f in finals)} | {len(reached)} of {len(seeds)} "
              f"| {median} |")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--collect", type=Path, metavar="DIR",
                        help="copy every run's metrics.csv from the sweep directory first")
    parser.add_argument("--at", type=int, metavar="EPOCH",
                        help="cut every curve at EPOCH (compare with the 20,000-epoch runs)")
    args = parser.parse_args(argv)
    if args.collect is not None:
        status = collect(args.collect)
        if status:
            return status
    return table(args.at)


if __name__ == "__main__":
    sys.exit(main())
