"""Where an epoch of an MPE game goes: the environment's steps against the network.

    python analysis/bench/mpe_epoch_cost.py [GAME] [--epochs 10] [--method dial] [--batch 32]

Trains ``--epochs`` epochs (no evaluation) after one warm-up epoch, with wall-clock
timers around the environment copies' ``step`` and ``reset`` (PettingZoo's ParallelEnv
wrapper and the environment's own code), around the adapter's ``step``, ``reset``,
``observe``, ``receive`` and ``action_mask`` (``ParallelEnvGame``: the environment plus the
translation), and around the whole run; the network (forward, backward, optimiser) is the
rest.  Prints the shares as ratios.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import protocolscope as ps
from protocolscope.games.parallel_env import ParallelEnvGame

SPENT: dict[str, float] = defaultdict(float)


def timed(owner: type, name: str, key: str) -> None:
    """Wrap ``owner.name`` so that its wall time adds up in ``SPENT[key]``."""
    inner = getattr(owner, name)

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            SPENT[key] += time.perf_counter() - start

    setattr(owner, name, wrapper)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("game", nargs="?", default="mpe-speaker-listener")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--method", default="dial")
    parser.add_argument("--batch", type=int, default=32)
    args = parser.parse_args()
    game = ps.make_game(args.game)
    env_type = type(game._envs[0])  # the ParallelEnv class of the copies
    timed(env_type, "step", "environment")
    timed(env_type, "reset", "environment")
    for name in ("step", "reset", "observe", "receive", "action_mask"):
        timed(ParallelEnvGame, name, "adapter")

    def config(epochs: int) -> ps.TrainConfig:
        return ps.TrainConfig(game=args.game, method=args.method, epochs=epochs,
                              batch_size=args.batch, eval_every=10**6, valid_episodes=0,
                              eval_episodes=1)

    ps.train(config(1), None, quiet=True)  # warm-up: the copies exist, imports are done
    SPENT.clear()
    start = time.perf_counter()
    ps.train(config(args.epochs), None, quiet=True)
    wall = time.perf_counter() - start
    env, adapter = SPENT["environment"], SPENT["adapter"] - SPENT["environment"]
    rest = wall - SPENT["adapter"]
    steps = args.epochs * args.batch * game.n_steps
    print(f"{args.game} {args.method} B={args.batch}, {args.epochs} epochs: "
          f"{wall / args.epochs:.3f} s/epoch; environment {env / wall:.2f} "
          f"({env / steps * 1e6:.0f} us per copy-step), adapter {adapter / wall:.2f}, "
          f"network and the rest {rest / wall:.2f}")


if __name__ == "__main__":
    main()
