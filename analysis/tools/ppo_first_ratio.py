"""Issue 41's diagnostic: does a PPO minibatch replay reproduce the collection's policy?

    python analysis/tools/ppo_first_ratio.py [--games colour-digit switch lewis] [--seed 0]

For each game, one epoch of ``--method ppo`` at the defaults: before each minibatch's
optimiser step the recorded episodes are replayed through the network, and the script
prints |log pi - log pi_old| over the alive agent steps of the first minibatch (before
any step: the replay's own error, batch norm on a minibatch included) and of the last
(after the epoch's steps: how far the policy moved).  A first-minibatch error near 0 means
the clipped ratio starts at 1.
"""

from __future__ import annotations

import argparse

import torch

from protocolscope.algorithms import ppo
from protocolscope.config import TrainConfig
from protocolscope.training.learner import Learner


def replay_errors(game: str, seed: int = 0) -> list[tuple[float, float]]:
    """(mean, max) |log pi - log pi_old| of each minibatch of one epoch, before its step."""
    config = TrainConfig(game=game, method="ppo", seed=seed)
    learner = Learner(config, config.make_game())
    seen: list[tuple[float, float]] = []
    loss = ppo.PPO.minibatch_loss

    def measured(self, learner, trace, ep, rows, advantages, returns, old_log_prob):
        with torch.no_grad():
            log_prob, _, _ = self.replay(learner, trace, ep, rows)
            error = (log_prob - old_log_prob).abs()
            alive = trace.alive[:, rows].unsqueeze(-1).expand_as(error)
            seen.append((error[alive].mean().item(), error[alive].max().item()))
        return loss(self, learner, trace, ep, rows, advantages, returns, old_log_prob)

    ppo.PPO.minibatch_loss = measured
    try:
        learner.train_epoch(torch.Generator().manual_seed(seed + 1), 0)
    finally:
        ppo.PPO.minibatch_loss = loss
    return seen


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", nargs="+", default=["colour-digit", "switch", "lewis"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for game in args.games:
        errors = replay_errors(game, args.seed)
        (m0, x0), (m1, x1) = errors[0], errors[-1]
        print(f"{game}: |log pi - log pi_old|, first minibatch mean {m0:.2g} max {x0:.2g}; "
              f"last ({len(errors)} steps) mean {m1:.2g} max {x1:.2g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
