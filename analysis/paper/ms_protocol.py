"""The Multi-Step protocol that the original code's settings learn, beside today's default's
(issue 40, item 5; docs/results.md, "The paper-order protocol, opened").

    python analysis/paper/ms_protocol.py [--episodes 1000] [--csv analysis/results/ms_protocol.csv]

For each shipped checkpoint of :data:`RUNS` it samples ``--episodes`` greedy episodes on
held-out digits (:func:`protocolscope.sample_episodes`, seed 0: what ``protocolscope analyze
CHECKPOINT --episodes 1000`` samples) and reads each sender's code of its digit with
:func:`protocolscope.analysis.digit_code_table`: ``P(bit = 1 | digit, step)``, each digit's
most frequent word, the distinct words and how well the word names the digit (MAP
decoding, in sample and on a held-out half).  Prints one row per (run, agent, digit);
``--csv`` writes them, the file the page's ``ms-protocol`` block reads.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from protocolscope import load_checkpoint, sample_episodes
from protocolscope.analysis import digit_code_table

ROOT = Path(__file__).resolve().parents[2]
OUTPUTS = ()  # the table goes to stdout, or to --csv
#: (label, shipped checkpoint)
RUNS = (("--preset original", "trained/multistep_dial_original/checkpoint.pt"),
        ("today's defaults", "trained/multistep_dial/checkpoint.pt"))
FIELDS = ("run", "checkpoint", "epoch", "agent", "digit", "word", "p_bit1", "n_words",
          "decoding", "held_out", "chance", "episodes")


def rows(episodes: int = 1000) -> list[dict[str, object]]:
    """One row per (run, agent, digit) of :data:`RUNS`' codes."""
    out = []
    for label, path in RUNS:
        checkpoint = load_checkpoint(ROOT / path)
        sampled = sample_episodes(checkpoint, n_episodes=episodes, seed=0)
        for agent in (0, 1):
            code = digit_code_table(sampled, agent=agent)
            for digit in range(10):
                out.append({"run": label, "checkpoint": path, "epoch": checkpoint.epoch,
                            "agent": agent + 1, "digit": digit, "word": code.codebook[digit],
                            "p_bit1": " ".join(f"{p:.2f}" for p in code.table[digit]),
                            "n_words": code.n_code_words,
                            "decoding": round(code.decoding_accuracy, 3),
                            "held_out": round(code.held_out_accuracy, 3),
                            "chance": round(code.chance, 3), "episodes": episodes})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--csv", type=Path, metavar="PATH", help="also write the rows here")
    args = parser.parse_args(argv)
    if args.episodes < 10:
        parser.error("--episodes must be at least 10")
    table = rows(args.episodes)
    print(" | ".join(FIELDS))
    for row in table:
        print(" | ".join(str(row[k]) for k in FIELDS))
    if args.csv:
        try:
            with open(args.csv, "w", newline="", encoding="utf-8") as fh:
                writer = csv.DictWriter(fh, fieldnames=FIELDS)
                writer.writeheader()
                writer.writerows(table)
        except OSError as err:
            print(f"ms_protocol: error: cannot write {args.csv}: {err.strerror}",
                  file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
