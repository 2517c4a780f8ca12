"""The tables of docs/results.md, from the committed learning curves.

    python analysis/summary.py

For each configuration: seeds, epochs, final normalised reward (mean of the last 5
evaluations, mean +- std over seeds), the fraction of seeds whose final reward is
>= 0.95 ("formed a protocol"), the median epoch at which 0.9 and 0.95 were first
reached, the mean wall time per run, and the trend: the mean test reward over the last
20 % of the epochs minus the 20 % before (near 0: the curve has flattened).
"""

from common import load_results, summarise


def main() -> None:
    results = load_results()
    print("| configuration | seeds | epochs | final (mean +- std) | solved | to 0.9 | to 0.95 "
          "| wall s | trend |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, seeds in results.items():
        s = summarise(seeds)
        print(f"| {name} | {s['seeds']} | {s['epochs']:.0f} | {s['final_mean']:.3f} +- "
              f"{s['final_std']:.3f} | {s['solved_fraction']:.2f} | {s['epochs_to_0.9']:.0f} | "
              f"{s['epochs_to_0.95']:.0f} | {s['wall_s_mean']:.0f} | {s['trend']:+.3f} |")


if __name__ == "__main__":
    main()
