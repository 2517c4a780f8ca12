"""Figure 3: Switch riddle learning curves (n = 3, n = 4) and the extracted protocol trees.

    python analysis/paper/fig3_switch.py [--out DIR]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import figure_args, need, new_figure, plot_methods, trained

from protocolscope import sample_episodes
from protocolscope.analysis import fit_switch_tree

OUTPUTS = ("fig3a_switch3.png", "fig3b_switch4.png", "fig3c_tree_n3.png", "fig3c_tree_n4.png")


def main() -> None:
    args = figure_args(__doc__.splitlines()[0])
    for prefix, name, title in (("switch3", "fig3a_switch3.png", "Switch, n = 3"),
                                ("switch4", "fig3b_switch4.png", "Switch, n = 4")):
        fig, (ax,) = new_figure()
        drawn = plot_methods(ax, prefix, title)
        if need(args, name, bool(drawn), f"results/{prefix}_*_s*.csv curves"):
            fig.savefig(args.out / name, dpi=120)
            print(f"wrote {args.out / name} ({', '.join(drawn)})")
    for n, name in ((3, "fig3c_tree_n3.png"), (4, "fig3c_tree_n4.png")):
        ckpt = trained(f"switch{n}_dial")
        if not need(args, name, ckpt is not None, f"trained/switch{n}_dial checkpoint"):
            continue
        tree = fit_switch_tree(sample_episodes(ckpt, n_episodes=1000, seed=0))
        fig, (ax,) = new_figure(width=9, height=5)
        tree.plot(ax=ax)
        ax.set_title(f"Switch n = {n}, DIAL: protocol tree (fidelity {tree.fidelity:.3f})")
        fig.savefig(args.out / name, dpi=120)
        print(f"wrote {args.out / name}: fidelity {tree.fidelity:.3f}\n{tree.text}")


if __name__ == "__main__":
    main()
