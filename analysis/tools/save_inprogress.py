"""Keep a sweep that outlives a working session: copy its unfinished runs into the
repository, so that the next session, on another machine, resumes them.

    python analysis/tools/save_inprogress.py runs/switch5 [runs/fig4_cd8 ...]

For each sweep directory: every run that has a ``checkpoint.pt`` and has not reached its
``epochs`` is copied to ``trained/inprogress/<sweep>/<run>/`` (``checkpoint.pt``,
``best.pt``, ``config.json``, ``run.json``, ``metrics.csv``; snapshots stay behind), with
the sweep's ``spec.toml``; runs already copied there that have since finished are removed
from it.  Every run's curve, finished or not, goes to ``analysis/results/<run>.csv``.
To resume on a new machine::

    cp -r trained/inprogress/<sweep> runs/<sweep>
    protocolscope sweep analysis/sweeps/<spec>.toml --out runs/<sweep> --workers 1

(the sweep skips what finished, resumes these, and starts the rest).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
INPROGRESS = ROOT / "trained" / "inprogress"
RESULTS = ROOT / "analysis" / "results"
OUTPUTS = ()  # it copies files; nothing to draw
KEEP = ("checkpoint.pt", "best.pt", "config.json", "run.json", "metrics.csv")


def last_epoch(run: Path) -> int:
    lines = (run / "metrics.csv").read_text().splitlines() if (run / "metrics.csv").is_file() \
        else []
    return int(float(lines[-1].split(",")[0])) if len(lines) > 1 else 0


def save(sweep: Path) -> tuple[int, int]:
    """(curves copied, runs kept in progress) of one sweep directory."""
    target = INPROGRESS / sweep.name
    curves = kept = 0
    for run in sorted(p for p in sweep.iterdir() if (p / "config.json").is_file()):
        if (run / "metrics.csv").is_file() and last_epoch(run) > 0:
            shutil.copyfile(run / "metrics.csv", RESULTS / f"{run.name}.csv")
            curves += 1
        epochs = json.loads((run / "config.json").read_text())["epochs"]
        here = target / run.name
        if not (run / "checkpoint.pt").is_file() or last_epoch(run) >= epochs:
            shutil.rmtree(here, ignore_errors=True)  # finished (its curve is kept) or new
            continue
        here.mkdir(parents=True, exist_ok=True)
        for name in KEEP:
            if (run / name).is_file():
                shutil.copyfile(run / name, here / name)
        kept += 1
    if kept:
        shutil.copyfile(sweep / "spec.toml", target / "spec.toml")
    elif target.is_dir() and not any(p.is_dir() for p in target.iterdir()):
        shutil.rmtree(target)
    return curves, kept


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweeps", nargs="+", type=Path, metavar="SWEEP_DIR")
    args = parser.parse_args(argv)
    for sweep in args.sweeps:
        if not (sweep / "spec.toml").is_file():
            print(f"save_inprogress: error: {sweep} is not a sweep directory (no spec.toml)",
                  file=sys.stderr)
            return 2
        curves, kept = save(sweep)
        print(f"{sweep.name}: {curves} curves to {RESULTS}, {kept} unfinished runs to "
              f"{INPROGRESS / sweep.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
