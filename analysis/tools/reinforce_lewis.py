"""Issue 41's diagnostic: textbook REINFORCE on the Lewis game, tabular, against which
``--method pg`` is measured.

    python analysis/tools/reinforce_lewis.py [--objects 8] [--epochs 3000] [--seeds 0 1 2]

A speaker with one logit per (object, word) and a listener with one per (word, object),
``2**bits = objects`` words, batches of 32 episodes, the score-function gradient of the
team reward with a running-mean baseline and an entropy bonus (0.01), Adam.  Prints the
greedy success rate every 500 epochs per seed and learning rate.  Measured on 2026-12-24
(AMD EPYC): 8 objects, lr 0.1, 3 seeds, every seed at 1.00 by epoch 500; lr 0.01, every
seed at 0.88-1.00 by epoch 1,500; ``--method pg`` on the same game (the C-Net, RMSProp)
stays at chance (0.11-0.15) for lr 5e-4 to 5e-3 and entropy 0.01 to 0.1 (docs/results.md,
"Learning rules compared").
"""

from __future__ import annotations

import argparse
import sys

import torch

OUTPUTS = ()  # the figures go to stdout


def reinforce(n_objects: int, epochs: int, lr: float, seed: int, batch: int = 32,
              entropy: float = 0.01) -> list[float]:
    """Greedy success every 500 epochs of one run."""
    gen = torch.Generator().manual_seed(seed)
    speaker = torch.zeros(n_objects, n_objects, requires_grad=True)
    listener = torch.zeros(n_objects, n_objects, requires_grad=True)
    opt = torch.optim.Adam([speaker, listener], lr=lr)
    baseline, curve = 0.0, []
    for epoch in range(epochs):
        obj = torch.randint(0, n_objects, (batch,), generator=gen)
        p_word = torch.softmax(speaker[obj], -1)
        word = torch.multinomial(p_word, 1, generator=gen).squeeze(1)
        p_act = torch.softmax(listener[word], -1)
        act = torch.multinomial(p_act, 1, generator=gen).squeeze(1)
        reward = (act == obj).float()
        logp = (p_word.gather(1, word[:, None]).log() + p_act.gather(1, act[:, None]).log())
        ent = -(p_word * p_word.log()).sum(-1) - (p_act * p_act.log()).sum(-1)
        loss = -((reward - baseline) * logp.squeeze(1)).mean() - entropy * ent.mean()
        baseline = 0.99 * baseline + 0.01 * reward.mean().item()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (epoch + 1) % 500 == 0:
            decoded = listener[speaker.argmax(1)].argmax(1)
            curve.append(float((decoded == torch.arange(n_objects)).float().mean()))
    return curve


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=3000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--lr", type=float, nargs="+", default=[0.01, 0.1])
    args = parser.parse_args(argv)
    for lr in args.lr:
        for seed in args.seeds:
            curve = reinforce(args.objects, args.epochs, lr, seed)
            print(f"lr {lr:g} seed {seed}: greedy success every 500 epochs "
                  + " ".join(f"{x:.2f}" for x in curve), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
