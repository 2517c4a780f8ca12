"""Why DIAL loses to RIAL on the MNIST games: the table and figure of docs/results.md.

    python analysis/paper/mnist_original.py --collect runs/mnist_original   # copy finished runs
    python analysis/paper/mnist_original.py                                  # table + figure

The runs come from ``analysis/sweeps/mnist_original_{multistep,colourdigit}.toml``.
``--collect DIR`` copies the ``metrics.csv`` of every finished run in the sweep
directory ``DIR`` to ``results/orig_<game>_<cell>_<method>_s<seed>.csv``, the cell read
from the run's ``config.json``.  Cell "defaults" is today's defaults, i.e. the Figure 4
runs (``results/{multistep,colourdigit}_{dial,rial}_s*.csv``), cut at the same budget.

``--evaluate SWEEP_DIR`` also measures the final checkpoint of every finished
``--bn-eval batch`` run with both batch norm modes (2,000 held-out episodes,
``results/orig_bn_eval.csv``).  Those runs train exactly as today's defaults do (the
mode only changes evaluation; a test checks it), so the pair isolates what batch
statistics at test time change, on the same weights.

For each game, method and cell: the final test reward (mean of the last 5
evaluations; mean +- sample std over seeds, ddof = 1), each seed's, how many seeds
reached 0.9 within the budget and their median first epoch.  The budget of a game is
the common budget of its new runs (the last epoch that all of them reached).
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import (
    FIGURES,
    RESULTS,
    common_budget,
    load_results,
    new_figure,
    plot_band,
    summarise,
    truncate,
    write_rows,
)

GAMES = {"multistep": "multi-step", "colourdigit": "colour-digit"}
TITLES = {"multistep": "Multi-Step MNIST (sigma 0.5)", "colourdigit": "Colour-Digit MNIST"}
#: cell -> what it changes on top of today's defaults (docs/learners.md has the flags)
CELLS = {
    "defaults": "today's defaults (Fig. 4 runs)",
    "original": "--preset original",
    "graves": "--optimizer graves (= --preset paper)",
    "bnbatch": "--bn-eval batch",
    "msgrelu": "--message-relu",
}
METHODS = ("dial", "rial")
OUTPUTS = ("mnist_original.png",)  # always strict: no results is a one-line error


def cell_of(config: dict) -> str | None:
    """The experiment cell of a run's config.json, None for a run of no cell."""
    graves = config.get("optimizer") == "graves"
    batch = config.get("bn_eval") == "batch"
    relu = bool(config.get("message_relu"))
    if graves and batch and relu:
        return "original"
    return {(True, False, False): "graves", (False, True, False): "bnbatch",
            (False, False, True): "msgrelu"}.get((graves, batch, relu))


def collect(sweep_dir: Path) -> int:
    """Copy the finished runs of ``sweep_dir`` into results/; returns how many."""
    from protocolscope.runs.rundir import CONFIG_FILE, METRICS_FILE, read_config

    game_key = {v: k for k, v in GAMES.items()}
    copied = 0
    for run in sorted(p for p in sweep_dir.iterdir() if (p / CONFIG_FILE).exists()):
        config = read_config(run)
        cell, game = cell_of(config), game_key.get(config.get("game"))
        metrics = run / METRICS_FILE
        if cell is None or game is None or not metrics.exists():
            continue
        rows = metrics.read_text().strip().splitlines()
        if len(rows) < 2 or int(rows[-1].split(",")[0]) != config["epochs"]:
            continue  # unfinished
        name = f"orig_{game}_{cell}_{config['method']}_s{config['seed']}.csv"
        shutil.copyfile(metrics, RESULTS / name)
        copied += 1
    return copied


BN_FIELDS = ("game", "method", "seed", "epoch", "episodes", "running", "batch")


def evaluate_bn(sweep_dir: Path, episodes: int) -> list[dict]:
    """Both batch norm modes on the final checkpoint of each finished bnbatch run."""
    from protocolscope import evaluate, load_checkpoint
    from protocolscope.runs.rundir import CHECKPOINT_FILE, read_config

    game_key = {v: k for k, v in GAMES.items()}
    rows = []
    for run in sorted(p for p in sweep_dir.iterdir() if (p / CHECKPOINT_FILE).exists()):
        config = read_config(run)
        if cell_of(config) != "bnbatch":
            continue
        ckpt = load_checkpoint(run / CHECKPOINT_FILE)
        if ckpt.epoch != config["epochs"]:
            continue
        row = {"game": game_key[config["game"]], "method": config["method"],
               "seed": config["seed"], "epoch": ckpt.epoch, "episodes": episodes}
        for mode in ("running", "batch"):
            row[mode] = evaluate(ckpt, episodes=episodes, bn_eval=mode)["normalised_reward"]
        rows.append(row)
    return rows


def print_bn_pairs(game: str) -> None:
    path = RESULTS / "orig_bn_eval.csv"
    if not path.exists():
        return
    rows = [r for r in read_rows(path) if r["game"] == game]
    if not rows:
        return
    print("\nThe same final weights (the bn-eval batch runs), evaluated both ways "
          f"({rows[0]['episodes']} held-out episodes):\n")
    print("| method | seed | running statistics | batch statistics |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['method'].upper()} | {r['seed']} | {float(r['running']):.3f} | "
              f"{float(r['batch']):.3f} |")


def read_rows(path: Path) -> list[dict]:
    import csv

    with open(path, encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def load_cells(game: str) -> tuple[float, dict[str, dict[str, dict]]]:
    """(budget, {method: {cell: {seed: curve}}}) of one game, every curve cut at the budget."""
    new = load_results(f"orig_{game}_")
    if not new:
        raise SystemExit(f"mnist_original: error: no results/orig_{game}_*.csv "
                         "(run the sweep, then --collect)")
    budget = min(common_budget(seeds) for seeds in new.values())
    cells: dict[str, dict[str, dict]] = {m: {} for m in METHODS}
    defaults = load_results(f"{game}_")
    for method in METHODS:
        for cell in CELLS:
            seeds = (defaults.get(f"{game}_{method}") if cell == "defaults"
                     else new.get(f"orig_{game}_{cell}_{method}"))
            if seeds:
                cells[method][cell] = {s: truncate(c, budget) for s, c in seeds.items()}
    return budget, cells


def print_table(game: str, budget: float, cells: dict[str, dict[str, dict]]) -> None:
    print(f"\n{TITLES[game]}, {budget:.0f} epochs\n")
    print("| method | cell | seeds | final (mean +- std) | per seed | reach 0.9 | "
          "median epoch to 0.9 |")
    print("|---|---|---|---|---|---|---|")
    for method in METHODS:
        for cell, seeds in cells[method].items():
            s = summarise(seeds)
            spread = "(1 seed)" if s["seeds"] < 2 else f"+- {s['final_std']:.3f}"
            to = s["epochs_to_0.9"]
            print(f"| {method.upper()} | {CELLS[cell]} | {s['seeds']} | "
                  f"{s['final_mean']:.3f} {spread} | "
                  f"{' / '.join(f'{f:.2f}' for f in s['finals'])} | "
                  f"{s['seeds_to_0.9']:.0f} of {s['seeds']} | "
                  f"{'-' if math.isnan(to) else f'{to:.0f}'} |")


def draw(results: dict[str, tuple[float, dict]], out: Path) -> Path:
    fig, axes = new_figure(ncols=2 * len(results), width=4.2, height=3.4)
    panels = [(g, m) for g in results for m in METHODS]
    for ax, (game, method) in zip(axes, panels, strict=True):
        _, cells = results[game]
        for i, (cell, seeds) in enumerate(cells[method].items()):
            plot_band(ax, seeds, CELLS[cell], color=f"C{i}")
        ax.set_title(f"{TITLES[game]}: {method.upper()}", fontsize=9)
        ax.set_xlabel("epoch")
        ax.set_ylabel("test reward / oracle")
        ax.set_ylim(-0.1, 1.05)
        ax.legend(fontsize=6)
    path = out / "mnist_original.png"
    fig.savefig(path, dpi=110)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--collect", type=Path, metavar="SWEEP_DIR",
                        help="first copy the finished runs of this sweep directory")
    parser.add_argument("--evaluate", type=Path, metavar="SWEEP_DIR",
                        help="also evaluate the bn-eval batch runs' checkpoints both ways")
    parser.add_argument("--episodes", type=int, default=2000,
                        help="episodes per evaluation (with --evaluate; default 2000)")
    parser.add_argument("--out", type=Path, default=FIGURES, help="where to write the PNG")
    args = parser.parse_args(argv)
    for flag in ("collect", "evaluate"):
        path = getattr(args, flag)
        if path is not None and not path.is_dir():
            parser.error(f"--{flag}: {path} is not a directory")
    if args.episodes < 1:
        parser.error(f"--episodes must be positive, got {args.episodes}")
    if args.collect is not None:
        print(f"collected {collect(args.collect)} finished runs into {RESULTS}")
    if args.evaluate is not None:
        write_rows(RESULTS / "orig_bn_eval.csv", BN_FIELDS,
                   evaluate_bn(args.evaluate, args.episodes))
    results = {game: load_cells(game) for game in GAMES
               if load_results(f"orig_{game}_")}
    if not results:
        parser.error("no results/orig_*.csv: run the sweeps, then --collect SWEEP_DIR")
    for game, (budget, cells) in results.items():
        print_table(game, budget, cells)
        print_bn_pairs(game)
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"\nwrote {draw(results, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
