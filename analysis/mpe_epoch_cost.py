"""Where an epoch of an MPE game goes: the environment's steps against the network.

    python analysis/mpe_epoch_cost.py [GAME] [--epochs 10] [--method dial] [--batch 32]

Trains ``--epochs`` epochs (no evaluation) under cProfile and splits the wall time into
the environment (every ``env.step`` and ``env.reset`` of the copies, their ParallelEnv
wrapper included), the adapter around it (``ParallelEnvGame.step``/``reset`` less the
environment) and the rest (the network forward and backward, the optimiser).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
import time

import protocolscope as ps


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("game", nargs="?", default="mpe-speaker-listener")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--method", default="dial")
    parser.add_argument("--batch", type=int, default=32)
    args = parser.parse_args()
    config = ps.TrainConfig(game=args.game, method=args.method, epochs=args.epochs,
                            batch_size=args.batch, eval_every=10**6, valid_episodes=0,
                            eval_episodes=1)
    ps.train(config, None, quiet=True)  # warm up: the copies exist, imports are done
    profile = cProfile.Profile()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory():
        profile.runcall(ps.train, config, None, quiet=True)
    wall = time.perf_counter() - start
    stats = pstats.Stats(profile)
    cumulative = {f"{func[0].rsplit('/', 1)[-1]}:{func[2]}": value[3]
                  for func, value in stats.stats.items()}

    def total(suffix: str) -> float:
        return sum(v for k, v in cumulative.items() if k.endswith(suffix))

    env = total("conversions.py:step") + total("conversions.py:reset")
    adapter = total("parallel_env.py:step") + total("parallel_env.py:reset") - env
    rest = wall - env - adapter
    print(f"{args.game} {args.method} B={args.batch}: {wall / args.epochs:.3f} s/epoch "
          f"(profiled): environment {env / wall:.0%}, adapter {adapter / wall:.0%}, "
          f"network and the rest {rest / wall:.0%}")


if __name__ == "__main__":
    main()
