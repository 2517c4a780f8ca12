"""Appendix C, second figure: multi-step DIAL, discretised test reward / noisy training reward.

    python analysis/appc_sigma_sweep.py [--out DIR]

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
threshold.

Runs: ``results/appc_steps<k>_sigma<s>_s<seed>.csv``; the Figure 4a runs
(``multistep_dial``: 5 steps, sigma 0.5) and ``multistep_dialsigma1`` (5 steps,
sigma 1) fill their cells too.  Cells without a run are left out.
"""

from __future__ import annotations

import re

import numpy as np
from common import RESULTS, figure_args, load_results, new_figure

from protocolscope.analysis import code_ceiling

SIGMAS = (0.0, 0.5, 1.0, 1.5, 2.0)
STEPS = (2, 3, 4, 5)
_CELL = re.compile(r"^appc_steps(?P<steps>\d+)_sigma(?P<sigma>[0-9.]+)$")
ALIASES = {"multistep_dial": (5, 0.5), "multistep_dialsigma1": (5, 1.0)}


def ratio(curve: dict[str, np.ndarray], last: int = 5) -> float:
    test = curve["test_reward"][-last:].mean()
    train = curve["train_reward"][-last:].mean()
    return float(test / train) if train > 0 else float("nan")


def collect() -> dict[tuple[int, float], dict[str, list[float]]]:
    """{(steps, sigma): {"ratio": [...], "test": [...], "train": [...], "epochs": [...]}}."""
    cells: dict[tuple[int, float], dict[str, list[float]]] = {}
    for name, seeds in load_results().items():
        match = _CELL.match(name)
        key = (int(match["steps"]), float(match["sigma"])) if match else ALIASES.get(name)
        if key is None:
            continue
        cell = cells.setdefault(key, {"ratio": [], "test": [], "train": [], "epochs": []})
        for curve in seeds.values():
            cell["ratio"].append(ratio(curve))
            cell["test"].append(float(curve["test_reward"][-5:].mean()))
            cell["train"].append(float(curve["train_reward"][-5:].mean()))
            cell["epochs"].append(float(curve["epoch"][-1]))
    return cells


def main() -> None:
    args = figure_args(__doc__.splitlines()[0])
    cells = collect()
    if not cells:
        print(f"no Appendix C runs under {RESULTS}")
        return
    print("| steps | sigma | runs | epochs | ceiling | train (noisy) | test (discrete) "
          "| test / train |")
    print("|---|---|---|---|---|---|---|---|")
    for (steps, sigma), cell in sorted(cells.items()):
        r = np.array(cell["ratio"])
        train = np.mean(cell["train"])
        over = " (over)" if train > code_ceiling(steps - 1) else ""
        print(f"| {steps} | {sigma:g} | {len(r)} | {min(cell['epochs']):.0f} | "
              f"{code_ceiling(steps - 1):.1f} | {train:.3f}{over} | {np.mean(cell['test']):.3f} | "
              f"{r.mean():.3f}" + (f" +- {r.std():.3f}" if len(r) > 1 else "") + " |")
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


if __name__ == "__main__":
    main()
