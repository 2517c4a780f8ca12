"""Does the target network's bootstrap still carry the message?  (issue 24, item 2)

    python analysis/paper/target_diagnostic.py [--episodes 1000]

No training.  For trained/multistep_rial and trained/multistep_dial: the checkpoint's
network plays ``--episodes`` greedy episodes (training digits, discrete channel, seed
0) and a copy of it plays the target alongside, on the same trajectory.  Then, for each
step t >= 1, the bit each agent receives at t is flipped (for both networks, at that
step only: everything the target saw before t is unchanged) and the script prints how
far ``max_u Q^-(t)``, the bootstrap of step t - 1's TD target, moves: the mean over
episodes and agents of |change|, beside the mean |max_u Q^-(t)|.  RIAL's message
head's bootstrap ``max_m Q_m^-(t)`` is printed too.

Three targets, the same weights:

* ``batch``: batch norm on the statistics of the unflipped batch (captured with
  momentum 1, then frozen, so one episode's flip does not move them), pixels in
  [0, 1]: protocolscope's target (``--target-bn batch``).
* ``initial``: batch norm in evaluation mode on the initial statistics (mean 0,
  variance 1), pixels in [0, 1].
* ``initial+raw``: the same on raw pixels 0..255, as the original code's target
  (``--target-bn initial --pixel-scale 255``).

A bootstrap that hardly moves when the bit is flipped cannot teach RIAL's earlier
steps which message was worth sending.  Measured (1,000 episodes): flipping the bit
multistep_rial receives at the last step moves its bootstrap by 0.137 with batch
statistics, 0.057 with the initial ones and 0.004 with the initial ones on raw pixels.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import torch

from protocolscope import load_checkpoint
from protocolscope.algorithms import get_channel
from protocolscope.algorithms.qlearning import TargetStep
from protocolscope.algorithms.rollout import rollout
from protocolscope.model.device import generator

TRAINED = Path(__file__).resolve().parents[2] / "trained"
OUTPUTS = ()  # the table goes to stdout; a missing checkpoint is a one-line error
NAMES = ("multistep_rial", "multistep_dial")
TARGETS = ("batch", "initial", "initial+raw")


class ScaledPixels:
    """A network whose image observations are multiplied by ``scale`` first (raw
    0..255 pixels from the [0, 1] ones the online network reads)."""

    def __init__(self, net, scale: float) -> None:
        self.net, self.scale = net, scale

    def stepper(self):
        return _ScaledStepper(self.net.stepper(), self.scale)


class _ScaledStepper:
    def __init__(self, run, scale: float) -> None:
        self.run, self.scale = run, scale

    def task_gates(self, obs):
        return self.run.task_gates(obs * self.scale)

    def __call__(self, obs, *args, **kwargs):
        return self.run(obs * self.scale, *args, **kwargs)


def _batch_norms(net):
    return [m for m in net.modules() if hasattr(m, "running_mean")]


def make_target(net, kind: str, ckpt, episodes: int, seed: int):
    """The target network of ``kind`` (module docstring) from ``net``'s weights."""
    target = copy.deepcopy(net)
    if kind == "batch":  # the unflipped batch's statistics, then frozen
        for module in _batch_norms(target):
            module.momentum = 1.0
        target.train()
        _play(net, target, ckpt, episodes, seed, None)
        return target.eval()
    for module in _batch_norms(target):
        module.running_mean.zero_()
        module.running_var.fill_(1.0)
    target.set_bn_eval("running").eval()
    return ScaledPixels(target, 255.0) if kind == "initial+raw" else target


def _play(net, target, ckpt, episodes: int, seed: int, flip_at: int | None):
    cfg = ckpt.config

    def hook(t, incoming):
        return 1.0 - incoming if t == flip_at else incoming

    with torch.inference_mode():
        channel = get_channel(cfg.method, ckpt.game.message_bits)
        observer = TargetStep(target, channel, own_messages=False,
                              message_q=cfg.method == "rial")
        trace = rollout(net, ckpt.game, episodes, generator(seed), channel=channel,
                        dru=cfg.make_dru("discrete"), observers=[observer], split="train",
                        channel_hook=hook)
        return trace


def measure(name: str, episodes: int, seed: int = 0) -> list[dict]:
    """One row per (target, step): mean |max Q^-(t)| and mean |change| on the flip."""
    ckpt = load_checkpoint(TRAINED / name / "checkpoint.pt")
    net = ckpt.net.eval()
    rows = []
    for kind in TARGETS:
        target = make_target(net, kind, ckpt, episodes, seed)
        base = _play(net, target, ckpt, episodes, seed, None)
        for t in range(1, ckpt.game.n_steps):
            flipped = _play(net, target, ckpt, episodes, seed, t)
            row = {"checkpoint": name, "target": kind, "t": t,
                   "q": float(base.extras["target_max"][t].abs().mean()),
                   "dq": float((flipped.extras["target_max"][t]
                                - base.extras["target_max"][t]).abs().mean())}
            if "qm_target_max" in base.extras:
                qm, qm_flipped = base.extras["qm_target_max"], flipped.extras["qm_target_max"]
                row["qm"] = float(qm[t].abs().mean())
                row["dqm"] = float((qm_flipped[t] - qm[t]).abs().mean())
            rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    args = parser.parse_args(argv)
    missing = [n for n in NAMES if not (TRAINED / n / "checkpoint.pt").is_file()]
    if missing:
        print(f"target_diagnostic: error: no trained/{missing[0]}/checkpoint.pt",
              file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    print(f"{args.episodes} greedy episodes, training digits, seed 0; the bit received at "
          "step t flipped")
    print("| checkpoint | target | t | mean abs max_u Q^-(t) | mean abs change | ratio "
          "| max_m Q_m^- (RIAL) | change |")
    print("|---|---|---|---|---|---|---|---|")
    for name in NAMES:
        for r in measure(name, args.episodes):
            ratio = r["dq"] / r["q"] if r["q"] > 0 else float("nan")
            msg = (f"{r['qm']:.4f} | {r['dqm']:.4f}" if "qm" in r else "- | -")
            print(f"| {r['checkpoint']} | {r['target']} | {r['t']} | {r['q']:.4f} | "
                  f"{r['dq']:.4f} | {ratio:.3f} | {msg} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
