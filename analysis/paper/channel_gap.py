"""How much of a DIAL protocol survives the threshold: discretised against noisy channel.

    python analysis/paper/channel_gap.py --evaluate RUNS_DIR [--episodes 2000]
    python analysis/paper/channel_gap.py [--out DIR]

DIAL trains through the noisy DRU (``sigma(m + noise)``) and is executed through the
threshold (``1{m > threshold}``).  When the sender keeps a message level near the
threshold, the receiver can still read it as a third level through the noisy channel
and the discretised protocol loses what that level carried (docs/results.md, "Why
Colour-Digit DIAL dips").

With ``--evaluate`` the script measures the final checkpoint of every DIAL run directory
in ``RUNS_DIR`` (``RUNS_DIR/*/checkpoint.pt``; other methods and unfinished runs are
skipped) on the same greedy held-out episodes through both channels, and the fraction of
the received messages (``Episodes.heard_messages``) whose pre-channel
activation ``m`` is within 1 of the threshold.  It writes ``results/channel_gap.csv``.
Without ``--evaluate`` it prints the table from that file and draws
``figures/channel_gap.png``.  ``trained/`` is a valid ``RUNS_DIR`` too.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import RESULTS, evaluate_args, evaluate_into, need, new_figure

import protocolscope
from protocolscope.errors import ProtocolscopeError

OUT_CSV = RESULTS / "channel_gap.csv"
OUTPUTS = ("channel_gap.png",)
FIELDS = ("run", "game", "seed", "epoch", "episodes", "discrete", "noisy", "near_threshold")
NEAR = 1.0  # |m - threshold| below this counts as near the threshold


def evaluate_runs(runs_dir: Path, episodes: int) -> list[dict]:
    """One row of :data:`FIELDS` per finished DIAL run in ``runs_dir``."""
    rows = []
    for path in sorted(runs_dir.glob("*/checkpoint.pt")):
        ckpt = protocolscope.load_checkpoint(path)
        cfg = ckpt.config
        if cfg.method != "dial" or ckpt.epoch != cfg.epochs:
            continue
        played = protocolscope.sample_episodes(ckpt, episodes)  # discretised channel
        discrete = float(played.episode_reward.mean()) / ckpt.game.oracle_reward()
        noisy = protocolscope.evaluate(ckpt, episodes=episodes,
                                       channel="training")["normalised_reward"]
        m = played.messages_raw[played.heard_messages()]  # nan below: none received
        near = float(np.mean(np.abs(m - cfg.threshold) < NEAR)) if m.size else float("nan")
        rows.append({"run": path.parent.name, "game": cfg.game, "seed": cfg.seed,
                     "epoch": ckpt.epoch, "episodes": episodes, "discrete": discrete,
                     "noisy": noisy,
                     "near_threshold": near})
        print(f"{path.parent.name}: discrete {discrete:.3f}, noisy {noisy:.3f}, "
              f"near the threshold {near:.3f}")
    if not rows:
        raise ProtocolscopeError(f"{runs_dir}: no finished DIAL run (*/checkpoint.pt)")
    return rows


def read_rows(path: Path = OUT_CSV) -> list[dict]:
    with open(path, encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def main() -> int:
    args = evaluate_args(__doc__.splitlines()[0],
                         "first measure the DIAL runs in DIR into results/channel_gap.csv",
                         2000)
    if not evaluate_into("channel_gap", evaluate_runs, args, OUT_CSV, FIELDS):
        return 2
    if not need(args, OUTPUTS[0], OUT_CSV.exists(),
                f"{OUT_CSV} (run with --evaluate RUNS_DIR first)"):
        return 0
    rows = read_rows()
    print("| run | epoch | discretised | noisy | noisy - discretised "
          f"| received m within {NEAR:g} of the threshold |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        gap = float(r["noisy"]) - float(r["discrete"])
        near = 100 * float(r["near_threshold"])
        print(f"| {r['run']} | {r['epoch']} | {float(r['discrete']):.3f} | "
              f"{float(r['noisy']):.3f} | {gap:+.3f} | "
              f"{'-' if np.isnan(near) else f'{near:.1f} %'} |")
    fig, (ax,) = new_figure(width=max(5.0, 0.45 * len(rows) + 1.5), height=3.8)
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [float(r["discrete"]) for r in rows], 0.4, label="discretised (execution)")
    ax.bar(x + 0.2, [float(r["noisy"]) for r in rows], 0.4, label="noisy DRU (training)")
    ax.set_xticks(x, [r["run"] for r in rows], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("greedy test reward / oracle")
    ax.set_title(f"DIAL: reward through each channel ({rows[0]['episodes']} episodes)")
    ax.legend(fontsize=8)
    path = args.out / "channel_gap.png"
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
