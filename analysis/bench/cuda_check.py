"""Exercise the CUDA path on a machine that has one (nothing else needs it).

    python analysis/bench/cuda_check.py [--epochs 200] [--members 8] [--out DIR]

Trains Switch n=3 DIAL as a single run and as a population of ``--members`` seeds with
``device="cuda"``, resumes the single run for 20 more epochs, loads its checkpoint on
the CPU, and evaluates and samples it on both devices; prints each step's wall time
beside the same work on the CPU (one thread), timed in this process.  Exits 2 with one
line where there is no CUDA device.  The test ``tests/test_device.py`` runs the short
version of this where a GPU exists; CI has none.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import torch

from protocolscope import TrainConfig, evaluate, load_checkpoint, sample_episodes, train
from protocolscope.runs.rundir import CHECKPOINT_FILE
from protocolscope.training.loop import train_population


def _timed(label: str, fn):
    t0 = time.perf_counter()
    result = fn()
    print(f"  {label:<44} {time.perf_counter() - t0:8.2f} s")
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=200)
    parser.add_argument("--members", type=int, default=8)
    parser.add_argument("--out", type=Path, default=None, help="default: a temporary dir")
    args = parser.parse_args(argv)
    if args.epochs < 1 or args.members < 2:
        parser.error("--epochs >= 1 and --members >= 2")
    if not torch.cuda.is_available():
        print("cuda_check: this machine has no CUDA device", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="cuda_check_"))
    print(f"device: {torch.cuda.get_device_name(0)}; results under {out}")
    base = TrainConfig(game="switch", epochs=args.epochs, eval_every=args.epochs)
    seeds = list(range(args.members))
    for device in ("cpu", "cuda"):
        cfg = dataclasses.replace(base, device=device)
        print(f"{device}:")
        where = out / device
        _timed(f"train {args.epochs} epochs", lambda c=cfg, w=where: train(
            c, w / "single", quiet=True, overwrite=True))
        _timed(f"population of {args.members}, {args.epochs} epochs", lambda c=cfg, w=where: (
            train_population(c, seeds, w / "population", quiet=True, overwrite=True)))
    more = dataclasses.replace(base, device="cuda", epochs=args.epochs + 20)
    _timed("cuda: resume for 20 epochs", lambda: train(more, out / "cuda" / "single",
                                                      quiet=True, resume=True))
    ckpt = load_checkpoint(out / "cuda" / "single" / CHECKPOINT_FILE)
    assert all(t.device.type == "cpu" for t in ckpt.net.state_dict().values())
    for device in ("cpu", "cuda"):
        result = _timed(f"{device}: evaluate 1000 episodes", lambda d=device: evaluate(
            ckpt, episodes=1000, device=d))
        print(f"    normalised reward {result['normalised_reward']:.3f}")
        _timed(f"{device}: sample 1000 episodes", lambda d=device: sample_episodes(
            ckpt, n_episodes=1000, device=d))
    print("cuda_check: every step ran")
    return 0


if __name__ == "__main__":
    sys.exit(main())
