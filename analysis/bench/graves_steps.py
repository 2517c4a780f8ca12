"""How large are Graves' RMSProp steps next to torch's RMSprop's, on real gradients?

    python analysis/bench/graves_steps.py [--game colour-digit] [--epochs 300]

Trains ``--epochs`` epochs with today's defaults (torch's RMSprop), and feeds every
epoch's gradient to both update rules' running statistics: torch's RMSprop
(``lr g / (sqrt(E[g^2]) + 1e-8)``, smoothing 0.99) and Graves' (``lr g /
sqrt(E[g^2] - E[g]^2 + 0.01)``, decay 0.95, optim.py).  Prints, at a few epochs, the
median absolute gradient element and the median ratio of the two rules' step sizes
over all parameters.  Both rules see the same gradients, so the ratio is the rules'
difference alone (docs/learners.md).
"""

from __future__ import annotations

import argparse
import sys

import torch

from protocolscope.config import TrainConfig
from protocolscope.training.learner import Learner


def _epoch_gradients(learner: Learner, gen: torch.Generator, params: list) -> list:
    """Train one epoch; the gradients its optimiser step used."""
    real_step = learner.optimizer.step
    grads: list[torch.Tensor] = []

    def step() -> None:
        grads.extend(p.grad.clone() for p in params)
        real_step()

    learner.optimizer.step = step
    try:
        learner.train_epoch(gen)
    finally:
        learner.optimizer.step = real_step
    return grads


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="colour-digit")
    parser.add_argument("--epochs", type=int, default=300)
    args = parser.parse_args(argv)
    if args.epochs < 1:
        parser.error("--epochs must be positive")
    torch.set_num_threads(1)
    cfg = TrainConfig(game=args.game)
    torch.manual_seed(0)
    learner = Learner(cfg, cfg.make_game())
    gen = torch.Generator().manual_seed(0)
    params = list(learner.net.parameters())
    sq_r = [torch.zeros_like(p) for p in params]  # torch RMSprop: E[g^2], alpha 0.99
    sq_g = [torch.zeros_like(p) for p in params]  # Graves: E[g^2], decay 0.95
    avg_g = [torch.zeros_like(p) for p in params]  # Graves: E[g]
    report = {1, 10, 100, args.epochs}
    print(f"{args.game}, torch's RMSprop training, lr {cfg.lr}:")
    print("| epoch | median abs gradient | median step ratio Graves / RMSprop |")
    print("|---|---|---|")
    for epoch in range(1, args.epochs + 1):
        grads = _epoch_gradients(learner, gen, params)
        ratios, sizes = [], []
        for i, g in enumerate(grads):
            sq_r[i].mul_(0.99).addcmul_(g, g, value=0.01)
            sq_g[i].mul_(0.95).addcmul_(g, g, value=0.05)
            avg_g[i].mul_(0.95).add_(g, alpha=0.05)
            rms = g.abs() / (sq_r[i].sqrt() + 1e-8)
            graves = g.abs() / (sq_g[i] - avg_g[i] ** 2).clamp(min=0).add(0.01).sqrt()
            keep = g != 0
            ratios.append((graves[keep] / rms[keep]).flatten())
            sizes.append(g.abs().flatten())
        if epoch in report:
            print(f"| {epoch} | {torch.cat(sizes).median():.2e} | "
                  f"{torch.cat(ratios).median():.2e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
