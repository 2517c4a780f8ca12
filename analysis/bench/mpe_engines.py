"""Environment steps per second of the MPE games' torch engine against the mpe2 adapter.

    python analysis/bench/mpe_engines.py                      # both games, B = 32, 256, 1024
    python analysis/bench/mpe_engines.py --games mpe-reference --batches 32 --rounds 5
    python analysis/bench/mpe_engines.py --epochs 10 --batches 64   # also whole training epochs

For each game and batch size ``B``, both engines play whole episodes through the game's
interface, as training drives it: ``reset``, then ``observe`` and ``step`` on each of the
``n_steps`` steps, with random moves and words drawn before the clock starts (the same
for both).  ``engine="mpe2"`` is the :class:`~protocolscope.games.parallel_env.ParallelEnvGame`
adapter, one ``env.step`` per copy; ``engine="torch"`` the batched world of
``protocolscope/games/mpe_torch.py``.  The engines take turns round by round (one untimed
warm-up episode each first: the adapter builds its copies then) and a rate is the median
over ``--rounds`` of ``B * n_steps`` copy-steps over the round's wall time.  The claim is
the ratio torch/adapter measured in the same run; the absolute rates, printed beside it,
depend on the machine and its load.  torch runs on ``--threads`` threads (1, training's
default; mpe2 is single-threaded numpy).

``--epochs N`` also trains ``N`` epochs of DIAL (no evaluation, after one warm-up epoch)
with each engine at each ``B``, taking turns twice, and prints the ratio of the median
epoch times: what the engine is worth once the network's share is counted.

A last section times JaxMARL's MPE versions of the same tasks (``jax.vmap`` of the jitted
step over B environments) where ``jaxmarl`` is importable, and is skipped with one line
where it is not.  Prints the CPU (``lscpu``) first.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "analysis"))  # analysis/: common.py
from common import cpu_name  # noqa: E402

import protocolscope as ps  # noqa: E402

OUTPUTS = ()  # the figures go to stdout
ENGINES = ("mpe2", "torch")
#: JaxMARL's names of the two tasks
JAXMARL_NAMES = {"mpe-speaker-listener": "MPE_simple_speaker_listener_v4",
                 "mpe-reference": "MPE_simple_reference_v3"}


def plan(game, batch_size: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, B, n) random moves and (T, B, n, bits) random 0/1 messages."""
    gen = torch.Generator().manual_seed(seed)
    shape = (game.n_steps, batch_size, game.n_agents)
    actions = torch.randint(0, game.n_actions, shape, generator=gen)
    messages = torch.randint(0, 2, (*shape, game.message_bits), generator=gen).float()
    return actions, messages


def episode_seconds(game, batch_size: int, actions: torch.Tensor, messages: torch.Tensor,
                    seed: int) -> float:
    """Wall seconds of one batch of whole episodes through the game's interface."""
    start = time.perf_counter()
    batch = game.reset(batch_size, torch.Generator().manual_seed(seed))
    for t in range(game.n_steps):
        game.observe(batch, t)
        game.step(batch, t, actions[t], messages[t])
    return time.perf_counter() - start


def compare(name: str, batch_size: int, rounds: int) -> dict[str, float]:
    """Median copy-steps per second of each engine on game ``name`` at ``batch_size``."""
    games = {engine: ps.make_game(name, engine=engine) for engine in ENGINES}
    actions, messages = plan(games["torch"], batch_size, seed=0)
    for game in games.values():  # warm-up: the adapter's copies, the first calls
        episode_seconds(game, batch_size, actions, messages, seed=0)
    seconds: dict[str, list[float]] = {engine: [] for engine in ENGINES}
    for k in range(rounds):
        order = ENGINES if k % 2 == 0 else ENGINES[::-1]
        for engine in order:
            seconds[engine].append(episode_seconds(games[engine], batch_size, actions,
                                                   messages, seed=k + 1))
    steps = batch_size * games["torch"].n_steps
    return {engine: steps / statistics.median(s) for engine, s in seconds.items()}


def epoch_seconds(name: str, batch_size: int, epochs: int) -> dict[str, float]:
    """Median seconds per training epoch (DIAL, no evaluation) of each engine."""

    def config(engine: str, n: int) -> ps.TrainConfig:
        return ps.TrainConfig(game=name, method="dial", epochs=n, batch_size=batch_size,
                              eval_every=10**6, valid_episodes=0, eval_episodes=1,
                              game_params={"engine": engine})

    for engine in ENGINES:  # warm-up
        ps.train(config(engine, 1), None, quiet=True)
    seconds: dict[str, list[float]] = {engine: [] for engine in ENGINES}
    for k in range(2):
        for engine in ENGINES if k % 2 == 0 else ENGINES[::-1]:
            start = time.perf_counter()
            ps.train(config(engine, epochs), None, quiet=True)
            seconds[engine].append((time.perf_counter() - start) / epochs)
    return {engine: statistics.median(s) for engine, s in seconds.items()}


def _jax_actions(jax, env, key, batch_size: int) -> dict:
    """One random action per agent and environment, JaxMARL's dict of (B,) arrays."""
    keys = jax.random.split(key, len(env.agents))
    return {a: jax.random.randint(k, (batch_size,), 0, env.action_space(a).n)
            for a, k in zip(env.agents, keys, strict=True)}


def jaxmarl_section(names: list[str], batches: list[int], steps: int, rounds: int,
                    torch_rates: dict[tuple[str, int], float]) -> None:
    """JaxMARL's jitted, vmapped step of the same tasks, where jaxmarl is importable.

    Its API as JaxMARL documents it (``jaxmarl.make``, ``env.reset(key)``,
    ``env.step(key, state, actions)``), run with jaxmarl 0.2.0 and jax 0.10.2 in a venv of
    their own; the ratio is against the torch engine's rate of the same B in this run."""
    try:
        import jax
        import jaxmarl
    except ImportError:
        print("JaxMARL: not importable here (pip install jaxmarl), section skipped")
        return
    print(f"JaxMARL {getattr(jaxmarl, '__version__', '?')} on {jax.devices()[0]}: "
          "jax.vmap(env.step) jitted, random actions, block_until_ready every step")
    for name in names:
        env = jaxmarl.make(JAXMARL_NAMES[name])
        reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
        for b in batches:
            keys = jax.random.split(jax.random.PRNGKey(0), b)
            _, state = reset(keys)
            jax.block_until_ready(step(keys, state, _jax_actions(jax, env, keys[0], b)))
            rates = []
            for r in range(rounds):
                acts = [_jax_actions(jax, env, jax.random.PRNGKey(r * steps + t), b)
                        for t in range(steps)]
                jax.block_until_ready(acts)
                start = time.perf_counter()
                for t in range(steps):
                    _, state, reward, _, _ = step(keys, state, acts[t])
                    jax.block_until_ready(reward)
                rates.append(b * steps / (time.perf_counter() - start))
            rate = statistics.median(rates)
            mine = torch_rates.get((name, b))
            versus = f"; torch/JaxMARL {mine / rate:.2f}x" if mine else ""
            print(f"{name} B={b}: JaxMARL {rate:,.0f} copy-steps/s{versus}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", nargs="+", default=list(JAXMARL_NAMES),
                        choices=list(JAXMARL_NAMES))
    parser.add_argument("--batches", type=int, nargs="+", default=[32, 256, 1024])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--epochs", type=int, default=0,
                        help="also train this many DIAL epochs with each engine (0: no)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"CPU: {cpu_name()}; torch {torch.__version__} on {args.threads} thread(s); "
          f"median of {args.rounds} rounds, the engines taking turns")
    ratios, torch_rates = [], {}
    for name in args.games:
        for b in args.batches:
            rates = compare(name, b, args.rounds)
            torch_rates[name, b] = rates["torch"]
            ratio = rates["torch"] / rates["mpe2"]
            ratios.append(ratio)
            print(f"{name} B={b}: torch/adapter {ratio:.1f}x (torch {rates['torch']:,.0f}, "
                  f"adapter {rates['mpe2']:,.0f} copy-steps/s)", flush=True)
    print(f"ratio torch/adapter: {min(ratios):.1f}x to {max(ratios):.1f}x")
    for name in args.games if args.epochs else ():
        for b in args.batches:
            spent = epoch_seconds(name, b, args.epochs)
            print(f"{name} B={b}, DIAL, {args.epochs} epochs: an epoch takes "
                  f"{spent['mpe2'] / spent['torch']:.2f}x less time with torch (torch "
                  f"{spent['torch']:.3f} s, adapter {spent['mpe2']:.3f} s)", flush=True)
    jaxmarl_section(args.games, args.batches, ps.make_game(args.games[0],
                                                          engine="torch").n_steps, args.rounds,
                    torch_rates)
    return 0


if __name__ == "__main__":
    sys.exit(main())
