"""Does the original code's target network decide Figure 4?  The table of
docs/results.md ("Why the MNIST results differ", the target network), from the curves
of analysis/sweeps/fig4_target.toml.

    python analysis/paper/fig4_target.py --collect runs/fig4_target
    python analysis/paper/fig4_target.py [--at 20000]
    python analysis/paper/fig4_target.py --figure analysis/figures/fig4_target.png

``--collect DIR`` copies each run's ``metrics.csv`` (finished or not) to
``analysis/results/fig4t_<run>.csv``; without flags the table is reprinted from those
committed curves.  Per game, method and cell: the seeds, the epochs every seed has
reached (the curves are cut there), the final test reward (the mean of the last five
evaluations; mean +- sample std over the seeds, ddof = 1, and each seed's), how many
seeds ever reached 0.9 and the median first epoch over all seeds, a seed that never got
there counting as later than every other ("-" when that median is infinite): the one
rule of docs/results.md, :func:`claims.median_epoch`.  ``--figure PATH`` also
draws the curves (mean +- sample std over the seeds): per game, DIAL and RIAL in cell (b)
(solid) and in cell (a) (dashed; the sweep's own cell (a) runs where collected, else the
Figure 4 runs ``analysis/results/{multistep,colourdigit}_{dial,rial}_s*.csv``).
"""

from __future__ import annotations

import argparse
import csv
import re
import shutil
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # analysis/paper/: claims.py
from claims import NEVER, median_epoch

RESULTS = Path(__file__).resolve().parents[1] / "results"
PREFIX = "fig4t_"
CELLS = {"tbninitial_px255": "(b) defaults + --target-bn initial --pixel-scale 255",
         "tbnbatch_px1": "(a) today's defaults",
         "tbninitial_px1": "defaults + --target-bn initial (fig4_cellb_2x2.toml)",
         "tbnbatch_px255": "defaults + --pixel-scale 255 (fig4_cellb_2x2.toml)",
         "presetoriginal": "(c) --preset original",
         "presetfirst-release": "(d) --preset first-release"}
#: a run of fig4_target.toml (cells a, b) or of fig4_presets.toml (cells c, d)
NAME = re.compile(r"fig4t_(?P<game>[a-z-]+?)_(?P<method>dial|rial)_"
                  r"(?P<cell>tbn[a-z]+_px[0-9.]+|preset[a-z-]+"
                  r"|presetoriginal_rl[a-z]+_st[a-z-]+_g[a-z]+_[a-z0-9]+)_s(?P<seed>\d+)")
#: a run of fig4_differences.toml: cell (c) with one setting at today's value
DIFFERENCE = re.compile(r"presetoriginal_rl(?P<receiver_layout>[a-z]+)_st(?P<bn_stats>[a-z-]+)"
                        r"_g(?P<bn_gamma_init>[a-z]+)_(?P<gru>[a-z0-9]+)")
ORIGINAL = {"receiver_layout": "full", "bn_stats": "per-agent", "bn_gamma_init": "uniform",
            "gru": "torch7"}


def cell_label(cellname: str) -> str:
    """The table's name of a cell: (a) to (d), or (c) with the settings that differ."""
    m = DIFFERENCE.fullmatch(cellname)
    if m is None:
        return CELLS.get(cellname, cellname)
    changed = [f"--{k.replace('_', '-')} {v}" for k, v in m.groupdict().items()
               if v != ORIGINAL[k]]
    return "(c) --preset original " + " ".join(changed)
OUTPUTS = ()  # the table goes to stdout; --collect writes analysis/results/fig4t_*.csv
#: the final checkpoints of the sweeps through both test channels (mnist_eval_channels.py
#: --runs ... --csv), one file per call: fig4t_channels*.csv
CHANNELS = "fig4t_channels*.csv"


def _curve(path: Path) -> list[dict[str, float]]:
    with open(path, encoding="utf-8") as fh:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(fh)]


def collect(sweep: Path) -> int:
    runs = sorted(p for p in sweep.iterdir()
                  if NAME.fullmatch(PREFIX + p.name) and (p / "metrics.csv").is_file()
                  and len((p / "metrics.csv").read_text().splitlines()) > 1)  # an evaluation
    if not runs:
        print(f"fig4_target: error: no run with a metrics.csv in {sweep}", file=sys.stderr)
        return 2
    for run in runs:
        shutil.copyfile(run / "metrics.csv", RESULTS / f"{PREFIX}{run.name}.csv")
    print(f"collected {len(runs)} curves into {RESULTS}")
    return 0


#: the cells in table order: (a), (b), (c), (d), then cell (c)'s one-difference variants
ORDER = [list(CELLS)[1], list(CELLS)[0], *list(CELLS)[2:]]


def _row_order(item: tuple[tuple[str, str, str], Any]) -> tuple[bool, int, str]:
    """Multi-Step first, then the cell, then the method."""
    (game, method, cellname), _ = item
    return game != "multi-step", ORDER.index(cellname) if cellname in ORDER else 9, method


def table(at: int | None = None) -> int:
    groups: dict[tuple[str, str, str, str], dict[int, list[dict[str, float]]]] = {}
    for path in sorted(RESULTS.glob(f"{PREFIX}*.csv")):
        m = NAME.fullmatch(path.stem)
        if m is None:
            continue
        rows = _curve(path)
        if rows:
            key = (m["game"], m["method"], m["cell"])
            groups.setdefault(key, {})[int(m["seed"])] = rows
    if not groups:
        print(f"fig4_target: error: no curves {RESULTS}/{PREFIX}*.csv (run --collect)",
              file=sys.stderr)
        return 2
    print("| game | method | cell | seeds | epochs | final (mean +- std) | per seed "
          "| reach 0.9 | median epoch to 0.9 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (game, method, cellname), seeds in sorted(groups.items(), key=_row_order):
        budget = min(int(rows[-1]["epoch"]) for rows in seeds.values())
        budget = budget if at is None else min(budget, at)
        finals, firsts = [], []
        for _, rows in sorted(seeds.items()):
            cut = [r for r in rows if r["epoch"] <= budget]
            finals.append(statistics.mean(r["test_normalised"] for r in cut[-5:]))
            firsts.append(next((r["epoch"] for r in cut if r["test_normalised"] >= 0.9), NEVER))
        reached = [e for e in firsts if e != NEVER]
        spread = f" +- {statistics.stdev(finals):.3f}" if len(finals) > 1 else ""
        cell = cell_label(cellname)
        median = median_epoch(firsts)
        median = "-" if median == NEVER else f"{median:.0f}"
        print(f"| {game} | {method} | {cell} | {len(seeds)} | {budget} "
              f"| {statistics.mean(finals):.3f}{spread} "
              f"| {' / '.join(f'{f:.2f}' for f in finals)} | {len(reached)} of {len(seeds)} "
              f"| {median} |")
    channels_table()
    return 0


def channels_table() -> None:
    """Per game, method and cell: the final checkpoints' held-out normalised reward through
    the threshold and through the continuous channel (the :data:`CHANNELS` files, when
    there are any)."""
    groups: dict[tuple[str, str, str], list[dict[str, str]]] = {}
    for path in sorted(RESULTS.glob(CHANNELS)):
        with open(path, encoding="utf-8") as fh:
            for row in csv.DictReader(fh):
                m = NAME.fullmatch(PREFIX + row["run"])
                if m:
                    groups.setdefault((m["game"], m["method"], m["cell"]), []).append(row)
    if not groups:
        return
    print()
    print(f"Final checkpoints, held-out digits, through both test channels ({CHANNELS}):")
    print("| game | method | cell | seeds | episodes | threshold (mean +- std) "
          "| continuous (mean +- std) |")
    print("|---|---|---|---|---|---|---|")
    for (game, method, cellname), rows in sorted(groups.items(), key=_row_order):
        cells = []
        for key in ("test_discrete", "test_continuous"):
            if key == "test_continuous" and method != "dial":
                cells.append("(discrete only)")
                continue
            values = [float(r[key]) for r in rows]
            spread = f" +- {statistics.stdev(values):.3f}" if len(values) > 1 else ""
            cells.append(f"{statistics.mean(values):.3f}{spread}")
        print(f"| {game} | {method} | {cell_label(cellname)} | {len(rows)} "
              f"| {rows[0]['episodes']} | {cells[0]} | {cells[1]} |")


FIG4_RUNS = {"multi-step": "multistep", "colour-digit": "colourdigit"}


def figure(path: Path) -> int:
    from common import METHOD_STYLE, load_results, new_figure, plot_band, read_curve

    fig, axes = new_figure(ncols=2)
    for ax, (game, prefix) in zip(axes, FIG4_RUNS.items(), strict=True):
        fig4 = load_results(prefix + "_")
        for method in ("dial", "rial"):
            color = METHOD_STYLE[method]["color"]
            for cellname, style, label in (("tbninitial_px255", "-", "(b) original target"),
                                           ("tbnbatch_px1", "--", "(a) today's target"),
                                           ("presetoriginal", ":", "(c) preset original")):
                pattern = f"{PREFIX}{game}_{method}_{cellname}_s*.csv"
                seeds = {int(c.stem.rsplit("_s", 1)[1]): read_curve(c)
                         for c in sorted(RESULTS.glob(pattern))}
                if not seeds and cellname == "tbnbatch_px1":
                    seeds = fig4.get(f"{prefix}_{method}", {})
                if seeds:
                    plot_band(ax, seeds, f"{method.upper()} {label}", color=color,
                              linestyle=style)
        ax.set_title(f"{game}: cell (b) against cell (a)")
        ax.set_xlabel("epoch (batches of 32 episodes)")
        ax.set_ylabel("test reward / oracle")
        ax.axhline(1.0, color="grey", lw=0.8, ls=":")
        ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--collect", type=Path, metavar="DIR",
                        help="copy every run's metrics.csv from the sweep directory first")
    parser.add_argument("--at", type=int, metavar="EPOCH",
                        help="cut every curve at EPOCH (compare with the 20,000-epoch runs)")
    parser.add_argument("--figure", type=Path, metavar="PATH",
                        help="also draw the curves into PATH (a PNG)")
    args = parser.parse_args(argv)
    if args.collect is not None:
        status = collect(args.collect)
        if status:
            return status
    status = table(args.at)
    if status == 0 and args.figure is not None:
        status = figure(args.figure)
    return status


if __name__ == "__main__":
    sys.exit(main())
