"""Why Colour-Digit DIAL's test curve dips: the protocol, or the evaluation?

    python analysis/paper/colourdigit_dips.py [--out DIR]
    python analysis/paper/colourdigit_dips.py --evaluate RUN_DIR [--episodes 1000]

Colour-Digit DIAL's greedy test reward falls from ~0.9 to ~0.45 at isolated
evaluations and is back at the next one, while its training reward (noisy channel,
averaged over the epochs between evaluations) stays level (docs/results.md).  A run
trained with ``protocolscope train colour-digit --method dial --epochs 10000
--eval-every 250 --snapshot-every 250`` keeps the network of every evaluation;
``--evaluate RUN_DIR`` measures each snapshot in four ways (held-out digits, greedy):

* ``train_reward``: the training reward recorded at that evaluation (noisy channel,
  epsilon-greedy, training digits, mean over the epochs since the last one), normalised;
* ``test_discrete``: the test reward as training recorded it (discretised channel,
  running batch norm statistics);
* ``test_noisy``: the same through the training channel (``Logistic(m + noise)``);
* ``test_recalibrated``: discretised, after re-estimating the message batch norm
  statistics on the discrete channel (``evaluate(..., recalibrate=True)``);
* ``parity_accuracy`` / ``colour_accuracy``: how well the best decoder reads agent 1's
  digit parity (colour) from its discretised message (``colour_digit_protocol``);
* ``m_colour<c>_<even|odd>``: the median of agent 1's message activation ``m`` (before
  the DRU) in each (colour, parity) cell (``ColourDigitProtocol.activation``); the
  threshold is at 0.

and writes ``results/colourdigit_dips.csv``.  Without ``--evaluate`` the script draws
``figures/colourdigit_dips.png`` from that CSV and prints the dips: once the protocol
has formed (the first evaluation within 0.1 of the run's best), the evaluations whose
recorded test reward is more than 0.2 below the median of the rest.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import (
    RESULTS,
    evaluate_args,
    evaluate_into,
    need,
    new_figure,
    read_curve,
)

import protocolscope
from protocolscope.analysis import colour_digit_protocol
from protocolscope.errors import ProtocolscopeError
from protocolscope.reports.runs import snapshot_files
from protocolscope.runs.rundir import METRICS_FILE

OUT_CSV = RESULTS / "colourdigit_dips.csv"
OUTPUTS = ("colourdigit_dips.png",)
CELLS = tuple((c, p) for c in (0, 1) for p in (0, 1))  # (colour, parity 0 even / 1 odd)
M_FIELDS = tuple(f"m_colour{c}_{'odd' if p else 'even'}" for c, p in CELLS)
FIELDS = ("epoch", "train_reward", "test_discrete", "test_noisy", "test_recalibrated",
          "parity_accuracy", "colour_accuracy", *M_FIELDS)
DIP = 0.2  # a dip: this far below the median recorded test reward once formed


def evaluate_snapshots(run_dir: Path, episodes: int) -> list[dict[str, float]]:
    """One row of :data:`FIELDS` per snapshot of ``run_dir`` (see the module docstring)."""
    snaps = [path for _, path in snapshot_files(run_dir)]
    if not snaps:
        raise ProtocolscopeError(f"{run_dir}: no snapshots (train with --snapshot-every)")
    train_reward = {int(e): r for e, r in zip(*(
        read_curve(run_dir / METRICS_FILE)[k] for k in ("epoch", "train_reward")),
        strict=True)}
    rows = []
    for path in snaps:
        ckpt = protocolscope.load_checkpoint(path)
        if ckpt.config.game != "colour-digit" or ckpt.config.method != "dial":
            raise ProtocolscopeError(f"{path}: a {ckpt.config.game}/{ckpt.config.method} "
                                     "checkpoint, not colour-digit/dial")

        def reward(ckpt=ckpt, **kw) -> float:
            return protocolscope.evaluate(ckpt, episodes=episodes, **kw)["normalised_reward"]

        protocol = colour_digit_protocol(protocolscope.sample_episodes(ckpt, episodes))
        medians = {f: float(protocol.activation[c, p, 0])
                   for f, (c, p) in zip(M_FIELDS, CELLS, strict=True)}
        rows.append({
            "epoch": ckpt.epoch,
            "train_reward": train_reward.get(ckpt.epoch, float("nan"))
            / ckpt.game.oracle_reward(),
            "test_discrete": reward(),
            "test_noisy": reward(channel="training"),
            "test_recalibrated": reward(recalibrate=True),
            "parity_accuracy": protocol.parity_accuracy,
            "colour_accuracy": protocol.colour_accuracy,
            **medians,
        })
        print(", ".join(f"{k} {v:.3f}" if k != "epoch" else f"epoch {v}"
                        for k, v in rows[-1].items()))
    return rows


def formed(curve: dict[str, np.ndarray]) -> int:
    """Index of the first evaluation within 0.1 of the run's best: the protocol exists."""
    test = curve["test_discrete"]
    return int(np.nonzero(test >= test.max() - 0.1)[0][0])


def dips(curve: dict[str, np.ndarray]) -> np.ndarray:
    """Evaluations after :func:`formed` more than :data:`DIP` below their median."""
    start = formed(curve)
    later = curve["test_discrete"][start:]
    return start + np.nonzero(later < np.median(later) - DIP)[0]


def main() -> int:
    args = evaluate_args(__doc__.splitlines()[0],
                         "first measure the snapshots of the run DIR into "
                         "results/colourdigit_dips.csv", 1000)
    if not evaluate_into("colourdigit_dips", evaluate_snapshots, args, OUT_CSV, FIELDS):
        return 2
    if not need(args, OUTPUTS[0], OUT_CSV.exists(),
                f"{OUT_CSV} (run with --evaluate RUN_DIR first)"):
        return 0
    curve = read_curve(OUT_CSV)
    low = dips(curve)
    start = formed(curve)
    print(f"protocol formed by epoch {curve['epoch'][start]:.0f}; {len(low)} dips among the "
          f"{len(curve['epoch']) - start} evaluations from there (recorded test reward more "
          f"than {DIP} below their median {np.median(curve['test_discrete'][start:]):.3f})")
    print("| epoch | recorded (discrete) | noisy channel | recalibrated | parity acc. "
          "| colour acc. | median m: " + " / ".join(M_FIELDS) + " |")
    print("|---|---|---|---|---|---|---|")
    for i in low:
        print(f"| {curve['epoch'][i]:.0f} | {curve['test_discrete'][i]:.3f} | "
              f"{curve['test_noisy'][i]:.3f} | {curve['test_recalibrated'][i]:.3f} | "
              f"{curve['parity_accuracy'][i]:.3f} | {curve['colour_accuracy'][i]:.3f} | "
              + " / ".join(f"{curve[f][i]:.1f}" for f in M_FIELDS) + " |")
    rest = np.setdiff1d(np.arange(start, len(curve["epoch"])), low)
    for name, idx in (("dips", low), ("other evaluations", rest)):
        if len(idx):
            print(f"mean over {name}: " + ", ".join(
                f"{k} {curve[k][idx].mean():.3f}" for k in FIELDS[2:7]) + "; median m "
                + ", ".join(f"{k[2:]} {np.median(curve[k][idx]):.1f}" for k in M_FIELDS))
    fig, (ax, bx, cx) = new_figure(ncols=3, width=4.6, height=3.6)
    for key, label in (("test_discrete", "discretised (recorded)"),
                       ("test_recalibrated", "discretised, recalibrated"),
                       ("test_noisy", "noisy channel")):
        ax.plot(curve["epoch"], curve[key], marker=".", label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel("test reward (normalised)")
    ax.set_title("Colour-Digit DIAL: test reward by channel")
    ax.legend(fontsize=8)
    for key, label in (("parity_accuracy", "parity"), ("colour_accuracy", "colour")):
        bx.plot(curve["epoch"], curve[key], marker=".", label=label)
    bx.set_xlabel("epoch")
    bx.set_ylabel("decoding accuracy from agent 1's message")
    bx.set_title("What the message encodes")
    bx.legend(fontsize=8)
    for key in M_FIELDS:
        cx.plot(curve["epoch"], curve[key], marker=".", label=key[2:].replace("_", ", "))
    cx.axhline(0.0, color="grey", lw=0.8, ls=":")
    cx.set_ylim(-4, 4)
    cx.set_xlabel("epoch")
    cx.set_ylabel("median message activation m (clipped view)")
    cx.set_title("Agent 1's m per (colour, parity); threshold 0")
    cx.legend(fontsize=7)
    path = args.out / "colourdigit_dips.png"
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
