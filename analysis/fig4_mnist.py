"""Figure 4: MNIST games learning curves, the multi-step digit code and the colour-digit protocol.

    python analysis/fig4_mnist.py [--out DIR]
"""

from common import figure_args, new_figure, plot_methods, trained

from protocolscope import sample_episodes
from protocolscope.analysis import colour_digit_protocol, digit_code_table


def main() -> None:
    args = figure_args(__doc__.splitlines()[0])
    for prefix, name, title in (("multistep", "fig4a_multistep.png", "Multi-Step MNIST"),
                                ("colourdigit", "fig4b_colourdigit.png", "Colour-Digit MNIST")):
        fig, (ax,) = new_figure()
        drawn = plot_methods(ax, prefix, title)
        if drawn:
            fig.savefig(args.out / name, dpi=120)
            print(f"wrote {args.out / name} ({', '.join(drawn)})")
    for run, name in (("multistep_dial", "fig4c_multistep_code.png"),
                      ("multistep_dial_s1", "fig4c_multistep_code_s1.png")):
        ckpt = trained(run)
        if ckpt is None:
            continue
        code = digit_code_table(sample_episodes(ckpt, n_episodes=1000, seed=0), agent=0)
        fig, (ax,) = new_figure(width=5, height=4.5)
        code.plot(ax=ax)
        ax.set_title(f"{run}\n{ax.get_title()}", fontsize=10)
        fig.savefig(args.out / name, dpi=120)
        print(f"wrote {name}: decoding accuracy {code.decoding_accuracy:.3f} "
              f"(held-out {code.held_out_accuracy:.3f}, chance {code.chance:.3f})")
    ckpt = trained("colourdigit_dial")
    if ckpt is not None:
        proto = colour_digit_protocol(sample_episodes(ckpt, n_episodes=1000, seed=0))
        fig, (ax,) = new_figure(width=5, height=3.5)
        proto.plot(ax=ax)
        fig.savefig(args.out / "fig4d_colourdigit_protocol.png", dpi=120)
        print(f"wrote fig4d_colourdigit_protocol.png: {proto.verdict} (parity "
              f"{proto.parity_accuracy:.3f}, colour {proto.colour_accuracy:.3f})")


if __name__ == "__main__":
    main()
