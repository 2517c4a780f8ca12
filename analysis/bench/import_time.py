"""The import time of ``protocolscope.analysis``, this checkout against another revision,
taking turns (issue 39: analysis loads no trainer).

    python analysis/bench/import_time.py --base 5e275ef --rounds 9

Checks ``--base`` out into a temporary git worktree and alternates fresh interpreters
that time ``import protocolscope.analysis`` with each package first on the path; prints
every round, the medians and their ratio, the number of protocolscope modules each
import loads, and the CPU (``lscpu``).  Benchmark on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "analysis"))  # analysis/: common.py
from common import base_worktree, cpu_name  # noqa: E402

OUTPUTS = ()  # the figures go to stdout

SNIPPET = r"""
import json, sys, time
start = time.perf_counter()
import protocolscope.analysis
seconds = time.perf_counter() - start
print(json.dumps({"s": seconds, "modules": sum(m.startswith("protocolscope")
                                              for m in sys.modules)}))
"""


def _time(tree: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", SNIPPET], env=env, capture_output=True,
                         text=True, check=True, cwd=tree)
    return json.loads(out.stdout.strip().splitlines()[-1])



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the revision to compare with")
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp, base_worktree(args.base, tmp) as base:
        print(f"CPU: {cpu_name()}; import protocolscope.analysis, base {args.base} against "
              "this checkout, alternating fresh interpreters")
        times: dict[str, list[float]] = {"base": [], "this": []}
        modules = {}
        for k in range(args.rounds):
            order = (("base", base), ("this", ROOT)) if k % 2 == 0 else (
                ("this", ROOT), ("base", base))
            for name, tree in order:
                found = _time(tree)
                times[name].append(found["s"])
                modules[name] = found["modules"]
            print(f"round {k + 1}: base {times['base'][-1] * 1e3:.0f} ms, "
                  f"this {times['this'][-1] * 1e3:.0f} ms", flush=True)
        med = {name: statistics.median(v) for name, v in times.items()}
        print(f"median: base {med['base'] * 1e3:.0f} ms ({modules['base']} protocolscope "
              f"modules), this {med['this'] * 1e3:.0f} ms ({modules['this']} modules); "
              f"ratio base/this {med['base'] / med['this']:.2f} over {args.rounds} rounds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
