"""Figure 4: MNIST games learning curves, the multi-step digit code and the colour-digit protocol.

    python analysis/paper/fig4_mnist.py [--out DIR]

It also prints, for every Colour-Digit checkpoint in trained/, what each agent's message
encodes (1,000 greedy episodes on held-out digits), what that pair of protocols is worth
at best (``colour_digit_value``) and the normalised reward of those episodes, and draws
both agents' tables of the DIAL-NS checkpoint (fig4e).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import TRAINED, figure_args, need, new_figure, plot_methods, trained

from protocolscope import sample_episodes
from protocolscope.analysis import colour_digit_protocol, digit_code_table
from protocolscope.games.colour_digit import colour_digit_value

OUTPUTS = ("fig4a_multistep.png", "fig4b_colourdigit.png", "fig4c_multistep_code.png",
           "fig4c_multistep_code_s1.png", "fig4d_colourdigit_protocol.png",
           "fig4e_colourdigit_ns_protocols.png")


def main() -> None:
    args = figure_args(__doc__.splitlines()[0])
    for prefix, name, title in (("multistep", "fig4a_multistep.png", "Multi-Step MNIST"),
                                ("colourdigit", "fig4b_colourdigit.png", "Colour-Digit MNIST")):
        fig, (ax,) = new_figure()
        drawn = plot_methods(ax, prefix, title)
        if need(args, name, bool(drawn), f"results/{prefix}_*_s*.csv curves"):
            fig.savefig(args.out / name, dpi=120)
            print(f"wrote {args.out / name} ({', '.join(drawn)})")
    for run, name in (("multistep_dial", "fig4c_multistep_code.png"),
                      ("multistep_dial_s1", "fig4c_multistep_code_s1.png")):
        ckpt = trained(run)
        if not need(args, name, ckpt is not None, f"trained/{run} checkpoint"):
            continue
        code = digit_code_table(sample_episodes(ckpt, n_episodes=1000, seed=0), agent=0)
        fig, (ax,) = new_figure(width=5, height=4.5)
        code.plot(ax=ax)
        ax.set_title(f"{run}\n{ax.get_title()}", fontsize=10)
        fig.savefig(args.out / name, dpi=120)
        print(f"wrote {name}: decoding accuracy {code.decoding_accuracy:.3f} "
              f"(held-out {code.held_out_accuracy:.3f}, chance {code.chance:.3f})")
    ckpt = trained("colourdigit_dial")
    if need(args, "fig4d_colourdigit_protocol.png", ckpt is not None,
            "trained/colourdigit_dial checkpoint"):
        proto = colour_digit_protocol(sample_episodes(ckpt, n_episodes=1000, seed=0))
        fig, (ax,) = new_figure(width=5, height=3.5)
        proto.plot(ax=ax)
        fig.savefig(args.out / "fig4d_colourdigit_protocol.png", dpi=120)
        print(f"wrote fig4d_colourdigit_protocol.png: {proto.verdict} (parity "
              f"{proto.parity_accuracy:.3f}, colour {proto.colour_accuracy:.3f})")
    colour_digit_agents(args)


def colour_digit_agents(args) -> None:
    """Each Colour-Digit checkpoint's two protocols, their value, and fig4e (DIAL-NS)."""
    print("| checkpoint | agent 0 sends (parity / colour accuracy) | agent 1 sends "
          "| best reward of that pair | reward of these episodes (+- s.e.) |")
    print("|---|---|---|---|---|")
    drawn = False
    for path in sorted(TRAINED.glob("colourdigit_*/checkpoint.pt")):
        run = path.parent.name
        ckpt = trained(run)
        episodes = sample_episodes(ckpt, n_episodes=1000, seed=0)
        protos = [colour_digit_protocol(episodes, agent=a) for a in (0, 1)]
        sends = [f"{p.verdict} ({p.parity_accuracy:.2f} / {p.colour_accuracy:.2f})"
                 for p in protos]
        reward = episodes.episode_reward / ckpt.game.oracle_reward()
        print(f"| {run} | {sends[0]} | {sends[1]} | "
              f"{colour_digit_value(protos[0].verdict, protos[1].verdict):.2f} | "
              f"{reward.mean():.3f} +- {reward.std(ddof=1) / len(reward) ** 0.5:.3f} |")
        if run == "colourdigit_dialns":
            fig, axes = new_figure(ncols=2, width=4.5, height=3.5)
            for ax, proto in zip(axes, protos, strict=True):
                proto.plot(ax=ax)
                ax.set_title(f"{run}, agent {proto.agent}: {proto.verdict}", fontsize=10)
            fig.savefig(args.out / "fig4e_colourdigit_ns_protocols.png", dpi=120)
            drawn = True
    if need(args, "fig4e_colourdigit_ns_protocols.png", drawn,
            "trained/colourdigit_dialns checkpoint"):
        print("wrote fig4e_colourdigit_ns_protocols.png")


if __name__ == "__main__":
    main()
