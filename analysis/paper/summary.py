"""The tables of docs/results.md, from the committed learning curves.

    python analysis/paper/summary.py

For each configuration: seeds, epochs, final normalised reward (mean of the last 5
evaluations; mean +- sample std over seeds, ddof = 1), the fraction of seeds whose
final reward is >= 0.95 ("formed a protocol"; "per seed": each seed's final value, in
seed order), the median epoch at which 0.9 and 0.95 were first reached (a seed that never reached it
counts as later than all others, so "-" when half or more never did; in brackets, how
many seeds did), the mean wall time per run, and the trend: the mean test reward over
the last 20 % of the epochs minus the 20 % before (near 0: the curve has flattened).

All seeds of a configuration are compared at their common budget (the last epoch every
seed reached).  Where some seeds were resumed for longer, a second row ("name, longer")
summarises just those seeds at their own budget.

    python analysis/paper/summary.py --reach 0.6 --prefix colourdigit_

prints instead, for each configuration whose name starts with the prefix, the first
epoch at which each seed's test reward reached the level (the whole curve, not just the
common budget) and their median ("-": never).  ``--at EPOCH`` first cuts every curve
at that epoch, so ``--prefix switch4_ --at 10000`` compares all methods at 10,000
epochs although some seeds ran to 20,000.

    python analysis/paper/summary.py --best --prefix switch4_

prints, for each configuration whose curves have validation columns, the evaluation
that ``best.pt`` holds (the first with the best ``valid_normalised``): per seed its
epoch and its validation and test figures, and the test figure's mean +- std over
seeds beside the last evaluation's (selected on validation, reported on test).
"""

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import (
    first_epoch_reaching,
    load_results,
    longer_seeds,
    median_epoch,
    summarise,
    truncate,
)

OUTPUTS = ()  # the tables go to stdout; no curves is a one-line error


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="The summary tables of docs/results.md.")
    parser.add_argument("--prefix", default="",
                        help="only the configurations whose name starts with this")
    parser.add_argument("--reach", type=float, metavar="LEVEL",
                        help="print the first epoch each seed reached LEVEL instead")
    parser.add_argument("--best", action="store_true",
                        help="print best.pt's evaluation (chosen on validation) instead")
    parser.add_argument("--at", type=int, metavar="EPOCH",
                        help="cut every curve at EPOCH first (compare at a smaller budget)")
    args = parser.parse_args(argv)
    results = load_results(args.prefix)
    if not results:
        parser.error(f"no committed curves match --prefix {args.prefix!r}")
    if args.at is not None:
        results = {name: {seed: truncate(curve, args.at) for seed, curve in seeds.items()}
                   for name, seeds in results.items()}
        if any(len(c["epoch"]) == 0 for seeds in results.values() for c in seeds.values()):
            parser.error(f"--at {args.at}: some curve has no evaluation by that epoch")
    if args.best:
        results = {name: seeds for name, seeds in results.items()
                   if all("valid_normalised" in c for c in seeds.values())}
        if not results:
            parser.error(f"--best: no curves matching --prefix {args.prefix!r} have "
                         "validation columns")
        _print_best(results)
    elif args.reach is not None:
        _print_reach(results, args.reach)
    else:
        _print_summary(results)
    return 0


def _print_reach(results, level: float) -> None:
    print(f"| configuration | seeds | first epoch at {level:g}, per seed | median |")
    print("|---|---|---|---|")
    for name, seeds in results.items():
        epochs = np.array([first_epoch_reaching(c, level) for c in seeds.values()])
        print(f"| {name} | {len(seeds)} | {' / '.join(_epoch(e) for e in epochs)} | "
              f"{_epoch(median_epoch(epochs))} |")


def _mean_std(values: list[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.3f} (1 seed)"
    return f"{np.mean(values):.3f} +- {np.std(values, ddof=1):.3f}"


def _print_best(results) -> None:
    print("| configuration | seeds | best.pt: epoch / valid / test, per seed | best.pt test "
          "(mean +- std) | last evaluation test (mean +- std) |")
    print("|---|---|---|---|---|")
    for name, seeds in results.items():
        cells, best_tests, last_tests = [], [], []
        for curve in seeds.values():
            k = int(np.argmax(curve["valid_normalised"]))  # argmax: the first of equals
            cells.append(f"{curve['epoch'][k]:.0f} / {curve['valid_normalised'][k]:.3f} / "
                         f"{curve['test_normalised'][k]:.3f}")
            best_tests.append(float(curve["test_normalised"][k]))
            last_tests.append(float(curve["test_normalised"][-1]))
        print(f"| {name} | {len(seeds)} | {'; '.join(cells)} | {_mean_std(best_tests)} | "
              f"{_mean_std(last_tests)} |")


def _print_summary(results) -> None:
    print("| configuration | seeds | epochs | final (mean +- std) | per seed | solved | to 0.9 "
          "| to 0.95 | wall s | trend |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, seeds in results.items():
        rows = [(name, summarise(seeds))]
        longer = longer_seeds(seeds)
        if longer:
            rows.append((f"{name}, longer", summarise(longer)))
        for label, s in rows:
            _print_row(label, s)


def _print_row(name: str, s: dict[str, float]) -> None:
    reach = [f"{_epoch(s[f'epochs_to_{x}'])} ({s[f'seeds_to_{x}']:.0f}/{s['seeds']})"
             for x in (0.9, 0.95)]
    spread = "(1 seed)" if s["seeds"] < 2 else f"+- {s['final_std']:.3f}"
    print(f"| {name} | {s['seeds']} | {s['epochs']:.0f} | {s['final_mean']:.3f} {spread} | "
          f"{' / '.join(f'{f:.2f}' for f in s['finals'])} | "
          f"{s['solved_fraction']:.2f} | {reach[0]} | {reach[1]} | "
          f"{s['wall_s_mean']:.0f} | {s['trend']:+.3f} |")


def _epoch(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.0f}"


if __name__ == "__main__":
    raise SystemExit(main())
