"""Scaling of training cost (docs/performance.md): ms per epoch against agents x steps and batch.

    python analysis/bench/bench_scaling.py [--out DIR]

Reads the committed ``results/bench_threads1.json`` and ``bench_threads2.json``
(``protocolscope bench --json``) and draws, for Switch DIAL with sharing, the time
per epoch against n * T (T = 4n - 6 grows with n) and against the batch size, each
beside its FLOP-bound time.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import RESULTS, figure_args, need, new_figure

OUTPUTS = ("bench_scaling.png",)


def main() -> None:
    args = figure_args(__doc__.splitlines()[0])
    runs = {}
    for threads in (1, 2):
        path = RESULTS / f"bench_threads{threads}.json"
        if path.exists():
            runs[threads] = json.loads(path.read_text())["sections"]
    if not need(args, OUTPUTS[0], bool(runs), f"benchmark JSON under {RESULTS}"):
        return
    fig, (ax_n, ax_b) = new_figure(ncols=2, width=4.5)
    for threads, sections in runs.items():
        rows = sections["agents"]
        x = [r["n_agents"] * r["n_steps"] for r in rows]
        ax_n.plot(x, [r["ms_per_epoch"] for r in rows], marker="o", label=f"{threads} thread(s)")
        rows = sections["batch"]
        ax_b.plot([r["batch_size"] for r in rows], [r["ms_per_epoch"] for r in rows],
                  marker="o", label=f"{threads} thread(s)")
        for r in sections["agents"]:
            per_agent_step = r["ms_per_epoch"] / (r["n_agents"] * r["n_steps"])
            print(f"threads={threads} n={r['n_agents']} T={r['n_steps']}: "
                  f"{r['ms_per_epoch']:.1f} ms, {per_agent_step:.2f} ms per agent-step, "
                  f"{r['ratio_to_bound']:.2f}x the FLOP bound")
    one = runs[min(runs)]
    ax_n.plot([r["n_agents"] * r["n_steps"] for r in one["agents"]],
              [r["flop_bound_ms"] for r in one["agents"]], ls=":", color="grey",
              label="FLOP bound (1 core)")
    ax_b.plot([r["batch_size"] for r in one["batch"]], [r["flop_bound_ms"] for r in one["batch"]],
              ls=":", color="grey", label="FLOP bound (1 core)")
    ax_n.set_xlabel("agents x steps (n = 3, 4, 6, 8)")
    ax_b.set_xlabel("batch size (episodes), n = 3")
    ax_b.set_xscale("log", base=2)
    for ax in (ax_n, ax_b):
        ax.set_ylabel("ms per training epoch")
        ax.legend(fontsize=8)
    ax_n.set_title("Switch DIAL: agents and steps")
    ax_b.set_title("Switch DIAL: batch size")
    path = args.out / "bench_scaling.png"
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
