"""Learning rules compared (docs/results.md): DIAL, RIAL, policy gradient and the
Gumbel-softmax channel on the same games (analysis/sweeps/learning_rules.toml).

    python analysis/paper/learning_rules.py --collect runs/learning_rules
    python analysis/paper/learning_rules.py

``--collect DIR`` copies each finished run's curve (one that reached its epochs; with
``--partial`` also one stopped before) to
``analysis/results/rules_*.csv`` and measures its protocol on 1,000 greedy test
episodes of its final checkpoint: signalling information about the game's meaning
(the first feature), and, on Lewis, topographic similarity and positional
disentanglement, each beside its shuffled baseline, into
``analysis/results/rules_metrics.csv`` (a run collected again replaces its row; the
others stay).  Without flags it reprints the table from those
committed files.  Final: the mean of the last five evaluations; mean +- sample std over
the seeds (ddof = 1); reach 0.9: how many seeds ever reached 0.9 and the median first
epoch of those that did.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import statistics
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results"
METRICS = RESULTS / "rules_metrics.csv"
GAMES = ("lewis", "lewis4", "switch", "parity", "colour-digit", "colour-digit-symbols")
#: pg-textbook: 0.2.0's pg (--no-advantage-norm), collected before pg standardised its
#: advantages
METHODS = ("dial", "rial", "pg-textbook", "pg", "gumbel", "ppo", "ppo-words",
           "ppo-words-ent05")
COLUMNS = ("signalling_information", "topographic_similarity", "positional_disentanglement")
OUTPUTS = ()  # the table goes to stdout; --collect writes analysis/results/rules_*


def _read_curve(path: Path) -> list[dict[str, float]]:
    with open(path, encoding="utf-8") as fh:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(fh)]


def _measure(checkpoint: Path) -> dict[str, float]:
    import protocolscope as ps

    ckpt = ps.load_checkpoint(checkpoint)
    episodes = ps.sample_episodes(ckpt, n_episodes=1000, seed=7)
    found = ps.analysis.protocol_metrics(episodes, n_shuffles=20, seed=0)
    meaning = ckpt.game.feature_specs()[0].name if ckpt.game.feature_specs() else None
    row: dict[str, float] = {}
    for column in COLUMNS:
        key = f"{column}[{meaning}]" if column == "signalling_information" else column
        result = found.results.get(key)
        row[column] = math.nan if result is None else result.value
        row[column + "_baseline"] = math.nan if result is None else result.baseline_mean
    return row


def collect(sweep: Path, partial: bool = False) -> int:
    rows = []
    for run in sorted(sweep.glob("rules_*")):
        metrics, checkpoint = run / "metrics.csv", run / "checkpoint.pt"
        if not (metrics.is_file() and checkpoint.is_file()):
            continue
        config = json.loads((run / "config.json").read_text())
        curve = _read_curve(metrics)
        if not curve:  # started, not yet evaluated: nothing to compare
            continue
        if int(curve[-1]["epoch"]) < int(config["epochs"]) and not partial:
            continue  # not finished: the table compares whole budgets
        shutil.copyfile(metrics, RESULTS / f"{run.name}.csv")
        rows.append({"run": run.name, **_measure(checkpoint)})
        print(f"collected {run.name}", flush=True)
    if not rows:
        print(f"learning_rules: error: no finished run in {sweep}", file=sys.stderr)
        return 2
    kept = {}  # the rows of runs collected before (other games, other sweeps), by name
    if METRICS.is_file():
        with open(METRICS, encoding="utf-8") as fh:
            kept = {row["run"]: row for row in csv.DictReader(fh)}
    kept.update({row["run"]: row for row in rows})
    tmp = METRICS.with_suffix(".csv.tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(kept[name] for name in sorted(kept))
    tmp.replace(METRICS)
    return 0


def _mean_std(values: list[float]) -> str:
    values = [v for v in values if math.isfinite(v)]
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} +- {statistics.stdev(values):.3f}"


def table() -> int:
    metrics = {}
    if METRICS.is_file():
        with open(METRICS, encoding="utf-8") as fh:
            metrics = {r["run"]: {k: float(v) for k, v in r.items() if k != "run"}
                       for r in csv.DictReader(fh)}
    print("| game | method | seeds | epochs | final (mean +- std) | reach 0.9 | median epoch "
          "to 0.9 | signalling information (baseline) | topographic similarity (baseline) "
          "| positional disentanglement (baseline) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    printed = 0
    for game in GAMES:
        for method in METHODS:
            curves = sorted(RESULTS.glob(f"rules_{game}_{method}_s*.csv"))
            if not curves:
                continue
            finals, reached, epochs = [], [], []
            cells = {c: [] for c in COLUMNS}
            bases = {c: [] for c in COLUMNS}
            for path in curves:
                rows = _read_curve(path)
                finals.append(statistics.mean(r["test_normalised"] for r in rows[-5:]))
                epochs.append(int(rows[-1]["epoch"]))
                first = next((r["epoch"] for r in rows if r["test_normalised"] >= 0.9), None)
                if first is not None:
                    reached.append(first)
                for c in COLUMNS:
                    m = metrics.get(path.stem, {})
                    cells[c].append(m.get(c, math.nan))
                    bases[c].append(m.get(c + "_baseline", math.nan))
            median = f"{statistics.median(reached):.0f}" if reached else "-"
            extra = [f"{_mean_std(cells[c])} ({_mean_std(bases[c])})" for c in COLUMNS]
            print(f"| {game} | {method} | {len(curves)} | {min(epochs)} | {_mean_std(finals)} "
                  f"| {len(reached)} of {len(curves)} | {median} | " + " | ".join(extra) + " |")
            printed += 1
    if not printed:
        print("learning_rules: error: no curves analysis/results/rules_*.csv (run --collect)",
              file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--collect", type=Path, metavar="DIR",
                        help="copy the finished runs' curves and measure their protocols")
    parser.add_argument("--partial", action="store_true",
                        help="with --collect, also runs stopped before their epochs (the "
                             "table then cuts a configuration where its seeds are)")
    args = parser.parse_args(argv)
    if args.collect is not None:
        status = collect(args.collect, partial=args.partial)
        if status:
            return status
    return table()


if __name__ == "__main__":
    sys.exit(main())
