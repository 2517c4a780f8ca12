"""Copy a finished run into the repository: its curve, and for seed 0 its checkpoint.

    python analysis/tools/export_run.py RUN_DIR NAME [--checkpoint auto|always|never]

writes ``analysis/results/NAME_s<seed>.csv`` (the learning curve) and the checkpoint
directory ``trained/NAME/``: an inference-only ``checkpoint.pt`` (weights and config,
no optimiser), ``best.pt`` where the run has one (chosen on validation:
docs/rundir.md), ``metrics.csv``, ``config.json``, ``run.json`` and ``command.txt``
(the exact command of every sitting of the run, from its ``run.json``).
``--checkpoint auto`` (the default)
exports the checkpoint for seed 0 only; ``always`` for any seed (into
``trained/NAME_s<seed>/`` when the seed is not 0); ``never`` writes the curve only
(sweep cells).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # analysis/: common.py
from common import RESULTS, TRAINED

from protocolscope import load_checkpoint
from protocolscope.errors import ProtocolscopeError
from protocolscope.runs.checkpoint import save_checkpoint
from protocolscope.runs.rundir import (
    BEST_FILE,
    CHECKPOINT_FILE,
    CONFIG_FILE,
    METRICS_FILE,
    RECORD_FILE,
    read_record,
    segments,
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("name")
    parser.add_argument("--checkpoint", choices=("auto", "always", "never"), default="auto",
                        help="export the checkpoint too: seed 0 only (auto), always, never")
    args = parser.parse_args(argv)
    run = args.run_dir
    try:
        ckpt = load_checkpoint(run / CHECKPOINT_FILE)
    except ProtocolscopeError as err:
        print(f"export_run: error: {err}", file=sys.stderr)
        return 2
    if ckpt.epoch != ckpt.config.epochs:
        print(f"{run}: unfinished ({ckpt.epoch}/{ckpt.config.epochs} epochs)", file=sys.stderr)
        return 1
    seed = ckpt.config.seed
    RESULTS.mkdir(exist_ok=True)
    shutil.copyfile(run / METRICS_FILE, RESULTS / f"{args.name}_s{seed}.csv")
    if args.checkpoint == "always" or (args.checkpoint == "auto" and seed == 0):
        dest = TRAINED / (args.name if seed == 0 else f"{args.name}_s{seed}")
        dest.mkdir(parents=True, exist_ok=True)
        save_checkpoint(dest / CHECKPOINT_FILE, ckpt.config, ckpt.net, ckpt.epoch,
                        wall_s=float(ckpt.meta.get("wall_s") or 0.0))
        for name in (METRICS_FILE, CONFIG_FILE, BEST_FILE):
            if (run / name).is_file():
                shutil.copyfile(run / name, dest / name)
        meta = read_record(run)
        (dest / "command.txt").write_text("".join(  # a resumed run: one command per sitting
            shlex.join(["protocolscope", *seg["command"][1:]]) + "\n" for seg in segments(meta)))
        (dest / RECORD_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    print(f"exported {run} as {args.name} (seed {seed})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
