"""Every shipped MNIST DIAL checkpoint through the threshold and the continuous test
channel, beside RIAL on the same episodes (issue 24, item 4).  Evaluation only.

    python analysis/paper/mnist_eval_channels.py [--episodes 2000]
    python analysis/paper/mnist_eval_channels.py --runs runs/fig4_presets \
        --game colour-digit --csv analysis/results/fig4t_channels_cd.csv

``--runs DIR ...`` evaluates the final checkpoint of every run directory in each DIR (a sweep's)
instead of trained/'s, and ``--csv PATH`` also writes the rows (atomically), so that
``analysis/paper/fig4_target.py`` can put cell (d)'s thresholded figures beside its curves.

For every checkpoint in trained/ of Multi-Step or Colour-Digit, DIAL or RIAL: greedy
play on ``--episodes`` episodes (seed 0; every checkpoint of a game plays the same
episodes) of the training and of the held-out digits.  DIAL is played through the
``discrete`` channel (the threshold, as ``protocolscope evaluate``) and through the
``continuous`` one (the noiseless training channel, ``Logistic(m)``: the channel the
original code's first release tested on, which never discretised).  RIAL's channel is
discrete whatever the setting, so it has one figure per split.  Rewards are
normalised by the oracle's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from protocolscope import evaluate, load_checkpoint

TRAINED = Path(__file__).resolve().parents[2] / "trained"
OUTPUTS = ()  # the table goes to stdout; no checkpoint at all is a one-line error
GAMES = ("multi-step", "colour-digit")
METHODS = ("dial", "rial")


def checkpoints(root: Path = TRAINED) -> list[tuple[str, object]]:
    """(name, checkpoint) of every MNIST DIAL and RIAL run in ``root`` (trained/ by
    default), game then method."""
    found = []
    for path in sorted(root.glob("*/checkpoint.pt")):
        ckpt = load_checkpoint(path)
        if ckpt.config.game in GAMES and ckpt.config.method in METHODS:
            found.append((path.parent.name, ckpt))
    found.sort(key=lambda item: (GAMES.index(item[1].config.game),
                                 METHODS.index(item[1].config.method), item[0]))
    return found


def measure(ckpt, episodes: int) -> dict[str, float]:
    """Normalised reward per (split, channel); RIAL's continuous is its discrete."""
    row = {}
    for split in ("train", "test"):
        for channel in ("discrete", "continuous"):
            if channel == "continuous" and ckpt.config.method != "dial":
                row[f"{split}_{channel}"] = row[f"{split}_discrete"]
                continue
            result = evaluate(ckpt, episodes=episodes, seed=0, split=split, channel=channel)
            row[f"{split}_{channel}"] = result["normalised_reward"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--runs", type=Path, nargs="+", metavar="DIR",
                        help="evaluate the run directories in each DIR instead of trained/")
    parser.add_argument("--csv", type=Path, metavar="PATH", help="also write the rows here")
    parser.add_argument("--game", choices=GAMES, help="only this game's runs")
    parser.add_argument("--method", choices=METHODS, help="only this method's runs")
    args = parser.parse_args(argv)
    roots = args.runs if args.runs is not None else [TRAINED]
    found = [item for root in roots if root.is_dir() for item in checkpoints(root)]
    root = " ".join(map(str, roots))
    found = [(n, c) for n, c in found if args.game in (None, c.config.game)
             and args.method in (None, c.config.method)]
    if not found:
        print(f"mnist_eval_channels: error: no multi-step or colour-digit checkpoint in "
              f"{root}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    print(f"{args.episodes} greedy episodes per split, seed 0; normalised reward")
    print("| checkpoint | game | method | epoch | sigma | train: threshold | train: "
          "continuous | test: threshold | test: continuous |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for name, ckpt in found:
        cfg = ckpt.config
        r = measure(ckpt, args.episodes)
        rows.append({"run": name, "epoch": ckpt.epoch, "episodes": args.episodes, **r})
        cells = " | ".join(
            f"{r[key]:.3f}" if cfg.method == "dial" or key.endswith("discrete") else "(same)"
            for key in ("train_discrete", "train_continuous", "test_discrete",
                        "test_continuous"))
        print(f"| {name} | {cfg.game} | {cfg.method}{'' if cfg.share_parameters else '-NS'} "
              f"| {ckpt.epoch} | {cfg.sigma:g} | {cells} |")
    if args.csv is not None:
        from protocolscope.runs.storage import atomic_write_text

        columns = list(rows[0])
        atomic_write_text(args.csv, ",".join(columns) + "\n" + "".join(
            ",".join(str(row[c]) for c in columns) + "\n" for row in rows))
        print(f"wrote {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
