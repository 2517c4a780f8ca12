"""Appendix B: the parity game, DIAL against RIAL, per seed.

    python analysis/paper/appb_parity.py [--out DIR]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import figure_args, load_results, need, new_figure

OUTPUTS = ("appb_parity.png",)
METHODS = ("dial", "rial")


def main() -> None:
    args = figure_args(__doc__.splitlines()[0])
    results = load_results("parity_")
    # one panel per method: without either one's curves the figure is skipped, not drawn half
    present = [need(args, OUTPUTS[0], bool(results.get(f"parity_{method}")),
                    f"results/parity_{method}_s*.csv curves") for method in METHODS]
    if not all(present):
        return
    fig, axes = new_figure(ncols=2, width=4.5)
    for ax, method in zip(axes, METHODS, strict=True):
        for seed, curve in sorted(results[f"parity_{method}"].items()):
            ax.plot(curve["epoch"], curve["test_normalised"], label=f"seed {seed}")
        ax.set(title=f"Parity, {method.upper()}", xlabel="epoch", ylabel="test reward / oracle",
               ylim=(-0.2, 1.1))
        ax.legend(fontsize=8)
    fig.savefig(args.out / "appb_parity.png", dpi=120)
    print(f"wrote {args.out / 'appb_parity.png'}")


if __name__ == "__main__":
    main()
