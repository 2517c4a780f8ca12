"""Appendix C: the DRU channel P(m_hat | m), distinguishable levels and Shannon capacity.

    python analysis/paper/appc_channel.py [--out DIR]
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import figure_args, new_figure

from protocolscope.analysis import channel_capacity, distinguishable_levels, plot_dru_density

OUTPUTS = ("appc_dru_density.png", "appc_capacity.png")  # no inputs: computed


def main() -> None:
    args = figure_args(__doc__.splitlines()[0])
    fig = plot_dru_density(sigmas=(0.5, 1.0, 2.0), eps=0.1)
    fig.savefig(args.out / "appc_dru_density.png", dpi=120)
    sigmas = np.array([0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0])
    fig, (ax_l, ax_c) = new_figure(ncols=2, width=4.5)
    for m_range in (5.0, 10.0, 20.0):
        caps = [channel_capacity(s, m_range=m_range).capacity_bits for s in sigmas]
        levels = [distinguishable_levels(s, m_range=m_range).count for s in sigmas]
        ax_c.plot(sigmas, caps, marker="o", label=f"|m| <= {m_range:g}")
        ax_l.plot(sigmas, np.log2(levels), marker="s", label=f"|m| <= {m_range:g}")
        rows = zip(sigmas, levels, caps, strict=True)
        print(f"|m| <= {m_range:g}: " + ", ".join(
            f"sigma {s:g}: {lv} levels / {c:.2f} bits" for s, lv, c in rows))
    ax_l.set(xlabel="sigma", ylabel="log2(distinguishable levels), eps = 0.1",
             title="Paper's construction")
    ax_c.set(xlabel="sigma", ylabel="capacity (bits)", title="Shannon capacity (Blahut-Arimoto)")
    for ax in (ax_l, ax_c):
        ax.axhline(1.0, color="grey", lw=0.8, ls=":")
        ax.legend(fontsize=8)
    fig.savefig(args.out / "appc_capacity.png", dpi=120)
    print(f"wrote {args.out / 'appc_dru_density.png'} and {args.out / 'appc_capacity.png'}")


if __name__ == "__main__":
    main()
