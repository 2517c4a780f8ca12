"""Figure 5: DIAL's message activations on Switch n = 3, trained with sigma = 2 and sigma = 0.

    python analysis/paper/fig5_histograms.py [--out DIR]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import figure_args, need, trained

from protocolscope import sample_episodes
from protocolscope.analysis import activation_histogram, bimodality, plot_activation_histograms

OUTPUTS = ("fig5_histograms.png",)
NAMES = {"switch3_dial": "sigma = 2", "switch3_dialsigma0": "sigma = 0"}


def main() -> None:
    args = figure_args(__doc__.splitlines()[0])
    ckpts = {name: trained(name) for name in NAMES}
    # the figure compares the two: without either one it is skipped, not drawn half
    present = [need(args, OUTPUTS[0], ckpt is not None, f"trained/{name} checkpoint")
               for name, ckpt in ckpts.items()]
    if not all(present):
        return
    runs = {NAMES[name]: sample_episodes(ckpt, n_episodes=1000, seed=0)
            for name, ckpt in ckpts.items()}
    for label, episodes in runs.items():
        values = activation_histogram(episodes).values
        print(f"{label}: bimodality {bimodality(values):.2f}, fraction |m| > 2: "
              f"{(abs(values) > 2).mean():.3f}")
    fig = plot_activation_histograms(runs, shared_range=False)
    fig.savefig(args.out / "fig5_histograms.png", dpi=120)
    print(f"wrote {args.out / 'fig5_histograms.png'}")


if __name__ == "__main__":
    main()
