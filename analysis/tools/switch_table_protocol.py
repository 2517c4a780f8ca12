"""Issue 43's reference: the best one-bit table protocol that a local search finds for the
switch riddle, against which DIAL's Switch n = 5 result is read.

    python analysis/tools/switch_table_protocol.py [--agents 5] [--restarts 4] [--rounds 0]

A table protocol is what every prisoner does in the room, as a function of the day, the
bulb it receives and how often it has been in the room before (0, 1, 2 or more): the bulb
it leaves and whether it says Tell.  The same table for every prisoner (a shared
network's symmetry).
A local search over the table's entries (``search``), from silence and from random
tables, then (``--rounds``) from random changes of the best table found, on one fixed set
of episodes drawn by the game itself (``protocolscope.games.switch``); the best table is
then scored on a fresh set, normalised by the game's oracle (Tell on the first day every
prisoner has been in the room).  It is a lower bound on what a one-bit protocol can
reach, not the optimum: DIAL's recurrent agents can remember more than the table sees.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from protocolscope.games.switch import Switch

OUTPUTS = ()  # the figures go to stdout
VISITS = 3  # 0, 1, 2 or more earlier visits


def rooms(n_agents: int, episodes: int, seed: int) -> tuple[np.ndarray, int]:
    """(episodes, T) the prisoner in the room each day, drawn by the game; and T."""
    game = Switch(n_agents)
    batch = game.reset(episodes, torch.Generator().manual_seed(seed))
    return batch.state["room"].numpy(), game.n_steps


def n_states(steps: int) -> int:
    return steps * 2 * VISITS


def play(table: np.ndarray, room: np.ndarray, n_agents: int) -> np.ndarray:
    """Each episode's reward under ``table`` (entries 0-3: bulb = entry & 1, Tell = entry >> 1)."""
    e, steps = room.shape
    rows = np.arange(e)
    visits = np.zeros((e, n_agents), np.int64)
    seen = np.zeros((e, n_agents), bool)
    bulb = np.zeros(e, np.int64)
    alive = np.ones(e, bool)
    reward = np.zeros(e)
    for t in range(steps):
        who = room[:, t]
        seen[rows, who] = True
        v = np.minimum(visits[rows, who], VISITS - 1)
        entry = table[(t * 2 + bulb) * VISITS + v]
        tell = alive & (entry >> 1 == 1)
        reward[tell] = np.where(seen[tell].all(axis=1), 1.0, -1.0)
        alive &= ~tell
        bulb = entry & 1
        visits[rows, who] += 1
    return reward


def search(room: np.ndarray, n_agents: int, start: np.ndarray,
           gen: np.random.Generator) -> tuple[np.ndarray, float]:
    """Local search from ``start``: change one entry, else light one state's bulb and make
    another state tell at once (lighting alone is worth nothing until someone tells on it,
    so single changes stall at silence), until neither raises the mean reward."""
    table = start.copy()
    best = play(table, room, n_agents).mean()

    def attempt(changes: list[tuple[int, int]]) -> bool:
        nonlocal best
        old = [(s, table[s]) for s, _ in changes]
        for s, entry in changes:
            table[s] = entry
        score = play(table, room, n_agents).mean()
        if score > best + 1e-12:
            best = score
            return True
        for s, entry in old:
            table[s] = entry
        return False

    while True:
        improved = False
        for s in gen.permutation(len(table)):
            for entry in range(4):
                if entry != table[s]:
                    improved |= attempt([(int(s), entry)])
        if improved:
            continue
        for s1 in gen.permutation(len(table)):
            for s2 in gen.permutation(len(table)):
                if s1 != s2 and not table[s1] & 1 and not table[s2] >> 1:
                    improved |= attempt([(int(s1), table[s1] | 1), (int(s2), table[s2] | 2)])
        if not improved:
            return table, best


def describe(table: np.ndarray, steps: int) -> list[str]:
    """One line per (bulb received, earlier visits): the days it lights and tells on."""
    lines = []
    for b in (0, 1):
        for v in range(VISITS):
            idx = [(t * 2 + b) * VISITS + v for t in range(steps)]
            light = [t + 1 for t, i in enumerate(idx) if table[i] & 1]
            tell = [t + 1 for t, i in enumerate(idx) if table[i] >> 1]
            lines.append(f"  bulb {b}, {v}{'+' if v == VISITS - 1 else ''} earlier visits: "
                         f"lights on days {light or '-'}; tells on days {tell or '-'}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=20000, help="the search's episodes")
    parser.add_argument("--test-episodes", type=int, default=200000)
    parser.add_argument("--restarts", type=int, default=4,
                        help="random starting tables beside silence")
    parser.add_argument("--rounds", type=int, default=0,
                        help="then this many times: change a share of the best table's "
                             "entries at random (--kick) and search again from there")
    parser.add_argument("--kick", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    room, steps = rooms(args.agents, args.episodes, args.seed)
    test, _ = rooms(args.agents, args.test_episodes, args.seed + 1)
    gen = np.random.default_rng(args.seed)
    size = n_states(steps)
    starts = [np.zeros(size, np.int64)] + [gen.integers(0, 2, size) for _ in range(args.restarts)]
    found = [search(room, args.agents, s, gen) for s in starts]
    table, train = max(found, key=lambda f: f[1])
    for _ in range(args.rounds):  # iterated local search: perturb the best, search again
        kicked = table.copy()
        where = gen.random(size) < args.kick
        kicked[where] = gen.integers(0, 4, int(where.sum()))
        again = search(room, args.agents, kicked, gen)
        found.append(again)
        if again[1] > train:
            table, train = again
    oracle = Switch(args.agents).oracle_reward()
    scores = play(table, test, args.agents)
    mean, se = scores.mean(), scores.std(ddof=1) / np.sqrt(len(scores))
    print(f"switch n = {args.agents}, T = {steps}, table of {size} states (day, bulb, "
          "earlier visits)")
    print(f"search episodes {args.episodes} (seed {args.seed}): starts, then rounds "
          + ", ".join(f"{f[1] / oracle:.4f}" for f in found) + " normalised")
    print(f"best table on {args.test_episodes} fresh episodes: reward {mean:.4f} +- {se:.4f} "
          f"(standard error), oracle {oracle:.5f}, normalised {mean / oracle:.4f} "
          f"+- {se / oracle:.4f}")
    print("\n".join(describe(table, steps)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
