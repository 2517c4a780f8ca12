"""The MPE results of docs/results.md ("Someone else's environment: MPE").

    python analysis/paper/mpe_results.py [--episodes 100]

Per method, over its three seeds (mean +- sample std, ddof = 1): the last evaluation's test
normalised reward (analysis/results/mpe_sl_<method>_s<seed>.csv) and the best
evaluation's; then each shipped checkpoint (trained/mpe_sl_<method>) played in the
original, unwrapped mpe2 environment (protocolscope.unwrapped.play_unwrapped) against
``evaluate`` on the same seeds.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import RESULTS, TRAINED

from protocolscope import evaluate, load_checkpoint
from protocolscope.unwrapped import play_unwrapped

METHODS = ("dial", "rial", "nocomm")


def curve(method: str, seed: int) -> list[dict[str, str]]:
    with open(RESULTS / f"mpe_sl_{method}_s{seed}.csv", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args()
    for method in METHODS:
        rows = [curve(method, s) for s in range(3)]
        last = [float(r[-1]["test_normalised"]) for r in rows]
        best = [max(float(x["test_normalised"]) for x in r) for r in rows]
        env = [float(r[-1]["test_reward"]) for r in rows]
        print(f"{method:>6}: epoch {rows[0][-1]['epoch']}, last test normalised "
              f"{statistics.mean(last):+.3f} +- {statistics.stdev(last):.3f}, best "
              f"{statistics.mean(best):+.3f} +- {statistics.stdev(best):.3f} (3 seeds; "
              f"per seed {', '.join(f'{x:+.3f}' for x in last)}; game reward "
              f"{statistics.mean(env):+.2f})")
    for method in METHODS:
        ckpt = load_checkpoint(TRAINED / f"mpe_sl_{method}" / "checkpoint.pt")
        batched = evaluate(ckpt, episodes=args.episodes, seed=11)
        played = play_unwrapped(ckpt, n_episodes=args.episodes, seed=11)
        print(f"{method:>6} seed 0 on {args.episodes} test episodes: evaluate "
              f"{batched['normalised_reward']:+.4f}, unwrapped mpe2 "
              f"{played['normalised_reward']:+.4f} (environment return "
              f"{played['env_return']:.3f})")


if __name__ == "__main__":
    main()
