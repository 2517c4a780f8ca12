"""Measure the MPE games' normalisation references (docs/games.md, "mpe-speaker-listener").

    python analysis/paper/mpe_references.py                 # the references: 1,000 test episodes
    python analysis/paper/mpe_references.py --steps 10 --games mpe-speaker-listener
    python analysis/paper/mpe_references.py --tune 200      # the controller's LEAD on 200 episodes
    python analysis/paper/mpe_references.py --still 200     # agents that never move: seeds 0..199

Prints, per game, the mean and sample std of the environment's own team return of the
scripted low reference (movers go to the landmarks' centroid, speakers say word 0) and
high reference (speakers name the landmark, movers go to the landmark they hear of).
"""

from __future__ import annotations

import argparse
import statistics

from protocolscope.games import mpe
from protocolscope.games.mpe import MPEReference, MPESpeakerListener, reference_returns


def still_returns(cls: type, episodes: int, steps: int) -> list[float]:
    """The environment's team return (the mean of the agents' rewards, summed over steps)
    when every agent takes action 0 (no move, word 0), environment seeds 0..episodes-1."""
    returns = []
    for seed in range(episodes):
        env = cls.declaration.make(max_cycles=steps)
        env.reset(seed=seed)
        total = 0.0
        while env.agents:
            _, rewards, _, _, _ = env.step(dict.fromkeys(env.agents, 0))
            total += statistics.fmean(rewards.values())
        returns.append(total)
    return returns


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=mpe.REFERENCE_EPISODES)
    parser.add_argument("--tune", type=int, default=0, help="episodes per LEAD tried")
    parser.add_argument("--steps", type=int, default=25, help="the horizon, n_steps")
    parser.add_argument("--games", nargs="*", default=["mpe-speaker-listener", "mpe-reference"])
    parser.add_argument("--still", type=int, default=0, metavar="N",
                        help="instead: the return of agents that never move, N episodes")
    args = parser.parse_args()
    for cls in (MPESpeakerListener, MPEReference):
        if cls.name not in args.games:
            continue
        if args.still:
            r = still_returns(cls, args.still, args.steps)
            print(f"{cls.name} n_steps={args.steps}: agents that never move "
                  f"{statistics.fmean(r):.2f} (std {statistics.stdev(r):.2f}), "
                  f"environment seeds 0..{args.still - 1}")
            continue
        game = cls.__new__(cls)  # no references yet: measure them
        game._setup(args.steps)
        game.reference_low = game.reference_high = 0.0
        if args.tune:
            for lead in (0.0, 0.2, 0.35, 0.5, 0.7):
                mpe.LEAD = lead
                low, high = reference_returns(game, args.tune, seed=1)
                print(f"{cls.name} LEAD={lead}: low {low.mean:.3f} high {high.mean:.3f}")
            continue
        low, high = reference_returns(game, args.episodes, seed=0)
        print(f"{cls.name} n_steps={args.steps}: low {low.mean:.6f} (std {low.std:.3f}), "
              f"high {high.mean:.6f} (std {high.std:.3f}), {args.episodes} episodes")


if __name__ == "__main__":
    main()
