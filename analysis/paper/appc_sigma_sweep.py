"""Appendix C, second figure: multi-step DIAL, discretised test reward / noisy training reward.

    python analysis/paper/appc_sigma_sweep.py [--out DIR]

Each cell is a DIAL run on multi-step MNIST with ``steps`` steps (``steps - 1`` bits
reach the guesser) and channel noise ``sigma``.  Its ratio is the paper's: the final
greedy test reward through the discretised channel (``test_reward``, mean of the last 5
evaluations) divided by the final training reward through the noisy channel
(``train_reward``, epsilon-greedy, mean over the same epochs).  A ratio near 1 means the
protocol survives discretisation; well below 1, the agents over-encoded (used
intermediate message levels that the threshold destroys).  One difference from the
paper: our test episodes draw held-out digits (the original code tested on its
training images), so the ratio here also contains the generalisation gap, a few
points on these runs (docs/results.md gives both splits for the trained/ checkpoints).

The "ceiling" column is the best normalised reward that any protocol of binary messages
can reach with ``steps - 1`` bits (``protocolscope.analysis.code_ceiling``: 0.2, 0.4,
0.8 and 1.0 for 2-5 steps).  A noisy-channel training reward above it is proof of
over-encoding: the continuous channel carried more than the bits that survive the
threshold.  "test / ceiling" is how close the discretised protocol comes to the best
binary one.

Runs: ``results/appc_steps<k>_sigma<s>_s<seed>.csv``; the Figure 4a runs
(``multistep_dial``: 5 steps, sigma 0.5) and ``multistep_dialsigma1`` (5 steps,
sigma 1) fill their cells too.  Cells without a run are left out.

    python analysis/paper/appc_sigma_sweep.py --evaluate RUNS_DIR [--episodes 2000]

first evaluates the final checkpoint of every cell run found in ``RUNS_DIR`` (the run
directories ``appc_steps<k>_sigma<s>_s<seed>``, ``multistep_dial_s<seed>`` and
``multistep_dialsigma1_s0``) greedily on the *training* digits, through the discretised
and through the noisy channel, and writes ``results/appc_final_eval.csv``.  Their
ratio, the last column of the table, is the discretisation loss alone: no held-out
digits, no exploration.
"""

from __future__ import annotations

import csv
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import (
    RESULTS,
    config_and_seed,
    evaluate_args,
    evaluate_into,
    load_results,
    need,
    new_figure,
)

import protocolscope
from protocolscope.analysis import code_ceiling
from protocolscope.runs.rundir import CHECKPOINT_FILE

SIGMAS = (0.0, 0.5, 1.0, 1.5, 2.0)
STEPS = (2, 3, 4, 5)
_CELL = re.compile(r"^appc_steps(?P<steps>\d+)_sigma(?P<sigma>[0-9.]+)$")
ALIASES = {"multistep_dial": (5, 0.5), "multistep_dialsigma1": (5, 1.0)}
FINAL_EVAL = RESULTS / "appc_final_eval.csv"
OUTPUTS = ("appc_sigma_sweep.png",)
EVAL_FIELDS = ("run", "steps", "sigma", "seed", "epoch", "episodes", "train_discrete",
               "train_noisy", "test_discrete")


def ratio(curve: dict[str, np.ndarray], last: int = 5) -> float:
    test = curve["test_reward"][-last:].mean()
    train = curve["train_reward"][-last:].mean()
    return float(test / train) if train > 0 else float("nan")


def collect() -> dict[tuple[int, float], dict[str, list[float]]]:
    """{(steps, sigma): {"ratio": [...], "test": [...], "train": [...], "epochs": [...]}}."""
    cells: dict[tuple[int, float], dict[str, list[float]]] = {}
    for name, seeds in load_results().items():
        key = cell_of(name)
        if key is None:
            continue
        cell = cells.setdefault(key, {"ratio": [], "test": [], "train": [], "epochs": []})
        for curve in seeds.values():
            cell["ratio"].append(ratio(curve))
            cell["test"].append(float(curve["test_reward"][-5:].mean()))
            cell["train"].append(float(curve["train_reward"][-5:].mean()))
            cell["epochs"].append(float(curve["epoch"][-1]))
    return cells


def cell_of(config: str) -> tuple[int, float] | None:
    match = _CELL.match(config)
    return (int(match["steps"]), float(match["sigma"])) if match else ALIASES.get(config)


def evaluate_runs(runs_dir: Path, episodes: int) -> list[dict[str, float | str]]:
    """Greedy rewards of every cell's final checkpoint in ``runs_dir``."""
    rows: list[dict[str, float | str]] = []
    for run in sorted(p for p in runs_dir.iterdir() if (p / CHECKPOINT_FILE).exists()):
        named = config_and_seed(run.name)
        key = cell_of(named[0]) if named else None
        if key is None:
            continue
        ckpt = protocolscope.load_checkpoint(run / CHECKPOINT_FILE)
        if ckpt.epoch != ckpt.config.epochs:
            print(f"skipping {run.name}: unfinished ({ckpt.epoch}/{ckpt.config.epochs})")
            continue
        row: dict[str, float | str] = {"run": run.name, "steps": key[0], "sigma": key[1],
                                       "seed": ckpt.config.seed, "epoch": ckpt.epoch,
                                       "episodes": episodes}
        for field, split, channel in (("train_discrete", "train", "discrete"),
                                      ("train_noisy", "train", "training"),
                                      ("test_discrete", "test", "discrete")):
            row[field] = protocolscope.evaluate(ckpt, episodes=episodes, split=split,
                                                channel=channel)["normalised_reward"]
        rows.append(row)
        print(f"{run.name}: " + ", ".join(f"{k} {row[k]:.3f}" for k in EVAL_FIELDS[-3:]))
    return rows


def read_final_eval(path: Path = FINAL_EVAL) -> dict[tuple[int, float], list[float]]:
    """{(steps, sigma): [discrete / noisy greedy reward on training digits, per seed]}."""
    out: dict[tuple[int, float], list[float]] = {}
    if not path.exists():
        return out
    with open(path, encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            noisy = float(row["train_noisy"])
            out.setdefault((int(row["steps"]), float(row["sigma"])), []).append(
                float(row["train_discrete"]) / noisy if noisy > 0 else float("nan"))
    return out


def main() -> int:
    args = evaluate_args(__doc__.splitlines()[0],
                         "first evaluate the cell runs in DIR into "
                         "results/appc_final_eval.csv", 2000)
    if not evaluate_into("appc_sigma_sweep", evaluate_runs, args, FINAL_EVAL, EVAL_FIELDS):
        return 2
    final = read_final_eval()
    cells = collect()
    if not need(args, OUTPUTS[0], bool(cells), f"Appendix C curves under {RESULTS}"):
        return 0
    print("| steps | sigma | runs | epochs | ceiling | train (noisy) | test (discrete) "
          "| test / train | test / ceiling | training digits: discrete / noisy |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (steps, sigma), cell in sorted(cells.items()):
        r = np.array(cell["ratio"])
        train, test = np.mean(cell["train"]), np.mean(cell["test"])
        ceiling = code_ceiling(steps - 1)
        over = " (over)" if train > ceiling else ""
        print(f"| {steps} | {sigma:g} | {len(r)} | {min(cell['epochs']):.0f} | "
              f"{ceiling:.1f} | {train:.3f}{over} | {test:.3f} | "
              f"{_mean_std(r)} | {test / ceiling:.3f} | "
              f"{_mean_std(np.array(final.get((steps, sigma), [])))} |")
    fig, (ax,) = new_figure(width=5.5, height=3.8)
    for i, sigma in enumerate(SIGMAS):
        points = [(steps, np.mean(cells[(steps, sigma)]["ratio"]))
                  for steps in STEPS if (steps, sigma) in cells]
        if points:
            x, y = zip(*points, strict=True)
            ax.plot(x, y, marker="o", color=f"C{i}", label=f"sigma = {sigma:g}")
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    ax.set_xticks(STEPS)
    ax.set_xlabel("steps (bits available: steps - 1)")
    ax.set_ylabel("test (discretised) / train (noisy)")
    ax.set_title("Multi-step DIAL: effect of channel noise")
    ax.legend(fontsize=8)
    path = args.out / "appc_sigma_sweep.png"
    fig.savefig(path, dpi=120)
    print(f"wrote {path} ({len(cells)} cells)")
    return 0


def _mean_std(values: np.ndarray) -> str:
    if values.size == 0:
        return "-"
    return f"{values.mean():.3f}" + (f" +- {values.std(ddof=1):.3f}" if values.size > 1 else "")


if __name__ == "__main__":
    sys.exit(main())
