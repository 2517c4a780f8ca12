"""MPE from scratch, side by side (issue 41, item 3; docs/results.md, "MPE from scratch").

    python analysis/paper/mpe_scratch.py runs/mpe_scratch_speaker_listener [--episodes 1000]
    python analysis/paper/mpe_scratch.py --table     # the committed rows, printed again

For every configuration of a sweep of ``analysis/sweeps/mpe_scratch_*.toml`` (its runs'
names without ``_s<seed>``) and each of its finished seeds: the greedy normalised return on
``--episodes`` test episodes (seed 11) of the final checkpoint; the environment's own
return (the normalised scale undone: ``low + x (high - low)``); what the words are worth
(the shuffle ablation's drop, :func:`protocolscope.analysis.message_ablation`); the bits
the words carry about the goal over 300 sampled episodes
(:func:`protocolscope.analysis.message_state_information`, beside its shuffled baseline);
whether the protocol formed (:func:`protocolscope.analysis.causal.protocol_formed`); the
training wall time and environment steps per second (B x 25 steps an epoch per run;
a population's members share one process, so a member's rate is the population's / S).
Writes ``analysis/results/mpe_scratch.csv`` (one row per run; a run measured again
replaces its row) and prints the mean +- sample std (ddof = 1) over seeds.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import RESULTS, cpu_name

TABLE = RESULTS / "mpe_scratch.csv"
FIELDS = ("run", "config", "game", "seed", "epochs", "normalised", "env_return", "drop",
          "bits", "bits_baseline", "formed", "wall_s", "env_steps_per_s")
_SEED = re.compile(r"_s(\d+)$")


def measure(run: Path, episodes: int) -> dict[str, object] | None:
    from protocolscope import evaluate, load_checkpoint, sample_episodes
    from protocolscope.analysis import message_ablation, message_state_information
    from protocolscope.analysis.causal import protocol_formed

    try:
        ckpt = load_checkpoint(run / "checkpoint.pt")
    except Exception:  # noqa: BLE001  (not started, or a half-written checkpoint)
        return None
    cfg = ckpt.config
    if ckpt.epoch < cfg.epochs:
        return None
    game = ckpt.game
    score = evaluate(ckpt, episodes=episodes, seed=11)["normalised_reward"]
    low, high = game.reference_low, game.reference_high
    row: dict[str, object] = {
        "run": run.name, "config": run.name[:_SEED.search(run.name).start()],
        "game": cfg.game, "seed": cfg.seed, "epochs": ckpt.epoch, "normalised": score,
        "env_return": low + score * (high - low), "drop": "", "bits": "", "bits_baseline": "",
        "formed": ""}
    if game.message_bits and cfg.method not in ("nocomm", "ppo-nocomm"):
        row["drop"] = message_ablation(ckpt, "shuffle", episodes, seed=11).drop
        info = message_state_information(sample_episodes(ckpt, 300, seed=0))
        row["bits"], row["bits_baseline"] = info.mi_bits, info.baseline_mean_bits
        row["formed"] = "yes" if protocol_formed(ckpt, n_episodes=episodes).formed else "no"
    with open(run / "metrics.csv", encoding="utf-8") as fh:
        wall = float(list(csv.DictReader(fh))[-1]["wall_s"])
    members = len(json.loads((run / "run.json").read_text()).get(
        "population", {}).get("seeds", [0]))
    row["wall_s"] = wall
    row["env_steps_per_s"] = ckpt.epoch * cfg.batch_size * game.n_steps / wall / members
    return row


def _epoch_of(run: Path) -> int | None:
    """The last epoch of a run's ``metrics.csv`` (None without one)."""
    try:
        with open(run / "metrics.csv", encoding="utf-8") as fh:
            return int(list(csv.DictReader(fh))[-1]["epoch"])
    except (OSError, IndexError, KeyError, ValueError):
        return None


def _mean_std(values: list[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} +- {statistics.stdev(values):.3f}"


def table_text(path: Path = TABLE) -> str:
    """The side-by-side table of the rows in ``path``: mean +- sample std over seeds."""
    with open(path, encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    configs: dict[str, list[dict[str, str]]] = {}
    for row in rows:
        configs.setdefault(row["config"], []).append(row)
    lines = ["| configuration | seeds | epochs | normalised (greedy, 1,000 test episodes) | "
             "environment return | words shuffled: drop | bits about the goal (shuffled) | "
             "formed | wall s, env steps/s per run (a shared machine: not speeds) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for config, runs in configs.items():
        def col(name: str, runs: list[dict[str, str]] = runs) -> list[float]:
            return [float(r[name]) for r in runs if r[name] != ""]
        formed = [r["formed"] for r in runs if r["formed"]]
        bits = (f"{_mean_std(col('bits'))} ({_mean_std(col('bits_baseline'))})"
                if col("bits") else "-")
        lines.append(
            f"| `{config}` | {len(runs)} | {runs[0]['epochs']} | {_mean_std(col('normalised'))} "
            f"| {_mean_std(col('env_return'))} | {_mean_std(col('drop'))} | {bits} | "
            + (f"{sum(f == 'yes' for f in formed)} of {len(formed)}" if formed else "-")
            + f" | {statistics.mean(col('wall_s')):.0f}, "
            f"{statistics.mean(col('env_steps_per_s')):.0f} |")
    return "\n".join(lines)


def table() -> int:
    if not TABLE.is_file():
        print(f"mpe_scratch: error: no {TABLE} (measure a sweep first)", file=sys.stderr)
        return 2
    print(table_text())
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweeps", nargs="*", type=Path)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--table", action="store_true", help="print the committed rows")
    parser.add_argument("--keep", action="store_true",
                        help="skip runs already measured at the same epoch")
    args = parser.parse_args(argv)
    if args.table or not args.sweeps:
        return table()
    print(f"CPU: {cpu_name()}", flush=True)
    kept: dict[str, dict[str, object]] = {}  # the committed rows, for --keep
    measured: dict[str, dict[str, object]] = {}
    if TABLE.is_file():
        with open(TABLE, encoding="utf-8") as fh:
            kept = {r["run"]: r for r in csv.DictReader(fh)}
    for sweep in args.sweeps:
        for run in sorted(p for p in sweep.iterdir() if p.is_dir() and _SEED.search(p.name)):
            if args.keep and run.name in kept and _epoch_of(run) == int(kept[run.name]["epochs"]):
                continue
            row = measure(run, args.episodes)
            if row is not None:
                measured[run.name] = row
                print(f"measured {run.name}: {row['normalised']:.3f}", flush=True)
    merge_rows(measured)
    return table()


def merge_rows(rows: dict[str, dict[str, object]], path: Path = TABLE) -> None:
    """Write ``rows`` (run name -> row of :data:`FIELDS`) into ``path`` atomically, replacing
    the rows of the same runs and keeping the others."""
    kept: dict[str, dict[str, object]] = {}
    if path.is_file():
        with open(path, encoding="utf-8") as fh:
            kept = {r["run"]: r for r in csv.DictReader(fh)}
    kept.update(rows)
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(FIELDS))
        writer.writeheader()
        writer.writerows(kept[name] for name in sorted(kept))
    tmp.replace(path)


if __name__ == "__main__":
    sys.exit(main())
