"""JaxMARL's IPPO on JaxMARL's own ports of the two MPE tasks: the last row of issue 41's
side-by-side table (docs/results.md, "MPE from scratch, side by side").

Two steps in two environments (JaxMARL needs jax; protocolscope needs torch):

    # 1. where jax, jaxmarl 0.2.0, distrax and PyYAML are installed (docs/beyond_the_paper.md):
    python analysis/paper/jaxmarl_ippo.py run --out runs/jaxmarl_ippo \
        --ippo JaxMARL/baselines/IPPO/ippo_ff_mpe.py
    # 2. with protocolscope installed:
    python analysis/paper/jaxmarl_ippo.py collect runs/jaxmarl_ippo

``run`` takes the user's copy of JaxMARL's ``baselines/IPPO/ippo_ff_mpe.py`` (the PyPI
release does not ship ``baselines/``), applies :data:`PATCHES` (each must match the file
exactly once, and each is printed as it is applied: without them the script does not run
on speaker-listener, whose agents' observation and action sizes differ), and calls its
``make_train`` with the hyperparameters of the ``config/ippo_ff_mpe.yaml`` beside it (16
environments, 128 steps, lr 2.5e-4, ...), ``ENV_NAME`` and ``TOTAL_TIMESTEPS`` set here;
``wandb``, ``hydra`` and ``omegaconf``, which only its ``main`` uses, are stubbed where
they are not installed.  The seeds are trained together, ``jax.vmap`` over their keys, as
its ``main`` does.  It then plays, for each seed, 1,000 test episodes greedily (the
environment action of highest probability; key 11), the same episodes with each listener's
heard words moved to another episode (the shuffle ablation), 300 sampled episodes (key 0)
for the information measure, and JaxMARL's own normalisation references on the same 1,000
episodes: protocolscope's two scripted pairs (``reference_returns`` in
``protocolscope/games/mpe.py``, whose controller constants are read from that file) on
JaxMARL's port.  Everything goes to ``OUT/<game>_s<seed>.npz`` and ``OUT/run.json`` (seed,
config, versions, git revision, CPU, the patches, wall times).

``collect`` reads them through protocolscope's public API (``Episodes.from_arrays``,
``message_state_information``), computes the columns of ``analysis/paper/mpe_scratch.py``
(normalised on JaxMARL's references; the drop in the same units; "formed" by
``protocol_formed``'s test, ``shuffle_test``, at 0.01) and merges the rows
``jaxmarl_ippo_<game>_s<seed>`` into ``analysis/results/mpe_scratch.csv``.  Their
"epochs" are IPPO updates (one update: ``NUM_ENVS x NUM_STEPS`` environment steps); wall
time includes jax's compilation, which is also recorded alone.
"""

from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "analysis"))  # analysis/: common.py, paper/mpe_scratch.py
sys.path.insert(0, str(ROOT / "analysis" / "paper"))
from common import cpu_name  # noqa: E402

#: protocolscope's game name -> JaxMARL's environment, and what the two steps need of it:
#: who moves and who speaks (an agent that does both takes move + 5 x word), where a
#: speaker's observation holds the goal colour it sees (its meaning) and a listener's the
#: word it hears, and whom each listener hears.  Observations: velocity 0:2, the three
#: landmarks' relative positions 2:8, then (reference) the colour, then the word.
TASKS = {
    "mpe-speaker-listener": dict(env="MPE_simple_speaker_listener_v4", vocab=3,
                                 movers=(1,), speakers=(0,), colour=(0, 3),
                                 comm={1: (8, 11)}, hears={1: 0}),
    "mpe-reference": dict(env="MPE_simple_reference_v3", vocab=10,
                          movers=(0, 1), speakers=(0, 1), colour=(8, 11),
                          comm={0: (11, 21), 1: (11, 21)}, hears={0: 1, 1: 0}),
}
N_STEPS, N_LANDMARKS = 25, 3
TEST_EPISODES, TEST_KEY, SAMPLED_EPISODES, SAMPLED_KEY = 1000, 11, 300, 0

#: (what, the text in JaxMARL's file, what it becomes): the patch the issue describes
PATCHES = (
    ("pad() gets its length (it was called without one) and a tuple shape",
     "jnp.zeros(z.shape[:-1] + [length - z.shape[-1]])",
     "jnp.zeros(z.shape[:-1] + (length - z.shape[-1],))"),
    ("the smaller observation is padded to the larger",
     "else pad(x[a]) for a in agent_list",
     "else pad(x[a], max_dim) for a in agent_list"),
    ("the network has the largest action count of the agents (it took agent 0's)",
     'network = ActorCritic(env.action_space(env.agents[0]).n, activation=config["ACTIVATION"])',
     'network = ActorCritic(max(env.action_space(a).n for a in env.agents), '
     'activation=config["ACTIVATION"])'),
    ("the network is built for the padded observation (it took agent 0's)",
     "init_x = jnp.zeros(env.observation_space(env.agents[0]).shape)",
     "init_x = jnp.zeros((max(env.observation_space(a).shape[-1] for a in env.agents),))"),
    ("each agent's action is a scalar per environment, modulo its own action count",
     'env_act = unbatchify(action, env.agents, config["NUM_ENVS"], env.num_agents)\n',
     'env_act = unbatchify(action, env.agents, config["NUM_ENVS"], env.num_agents)\n'
     '                env_act = {a: jnp.squeeze(v, -1) % env.action_space(a).n '
     'for a, v in env_act.items()}\n'),
    ("the per-update wandb.log callback is left out (wandb is off; on reference, 2 seeds "
     "vmapped, the io_callback left training blocked at 0 % CPU here)",
     "            jax.experimental.io_callback(callback, None, metric)\n", ""),
)


def patched_source(path: Path) -> tuple[str, list[str]]:
    """The text of JaxMARL's ``ippo_ff_mpe.py`` at ``path`` with :data:`PATCHES` applied,
    and what each did; one line why (SystemExit) where the file is not the expected one."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SystemExit(
            f"jaxmarl_ippo: error: cannot read --ippo {path}: {exc.strerror}") from None
    done = []
    for what, old, new in PATCHES:
        n = text.count(old)
        if n != 1:
            raise SystemExit(f"jaxmarl_ippo: error: {path} is not the expected ippo_ff_mpe.py: "
                             f"the patch '{what}' matches {n} times, not once")
        text = text.replace(old, new)
        done.append(what)
    return text, done


def _stub_missing() -> list[str]:
    """Empty stand-ins for the modules only JaxMARL's ``main`` uses, where absent."""
    import importlib.util

    stubbed = []
    if importlib.util.find_spec("wandb") is None:
        sys.modules["wandb"] = types.SimpleNamespace(log=lambda *a, **k: None, init=None)
        stubbed.append("wandb")
    if importlib.util.find_spec("hydra") is None:
        sys.modules["hydra"] = types.SimpleNamespace(main=lambda **k: (lambda f: f))
        stubbed.append("hydra")
    if importlib.util.find_spec("omegaconf") is None:
        sys.modules["omegaconf"] = types.SimpleNamespace(OmegaConf=None)
        stubbed.append("omegaconf")
    return stubbed


def load_ippo(path: Path) -> tuple[types.ModuleType, list[str], list[str]]:
    text, done = patched_source(path)
    stubbed = _stub_missing()
    module = types.ModuleType("jaxmarl_ippo_ff_mpe_patched")
    sys.modules[module.__name__] = module  # flax's dataclasses look their module up
    exec(compile(text, f"{path} (patched)", "exec"), module.__dict__)  # noqa: S102
    return module, done, stubbed


def ippo_config(path: Path, env_name: str, timesteps: int) -> dict:
    """The hyperparameters of ``config/ippo_ff_mpe.yaml`` beside ``path``."""
    import yaml

    cfg_path = path.parent / "config" / "ippo_ff_mpe.yaml"
    try:
        config = yaml.safe_load(cfg_path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SystemExit(f"jaxmarl_ippo: error: cannot read {cfg_path}: {exc.strerror}") from None
    config.update(ENV_NAME=env_name, TOTAL_TIMESTEPS=timesteps, ENV_KWARGS={})
    for key in ("NUM_ENVS", "NUM_STEPS", "UPDATE_EPOCHS", "NUM_MINIBATCHES"):
        config[key] = int(config[key])
    return config


def controller_constants() -> dict[str, float]:
    """LEAD and DEADBAND of protocolscope's scripted controller, read (not imported: no
    torch here) from ``protocolscope/games/mpe.py``."""
    tree = ast.parse((ROOT / "protocolscope" / "games" / "mpe.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if (isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Tuple)
                and [t.id for t in node.targets[0].elts] == ["LEAD", "DEADBAND"]):
            return dict(zip(("LEAD", "DEADBAND"), ast.literal_eval(node.value), strict=True))
    raise SystemExit("jaxmarl_ippo: error: no 'LEAD, DEADBAND = ...' in protocolscope/games/mpe.py")


# ------------------------------------------------------------------------------ playing
def make_player(env, task: dict, network):
    """``play(params, key, episodes, mode, perm=None)`` -> the (E, T, n) actions, (E, T)
    team rewards and (E, ...) goals of ``episodes`` episodes from ``key``: ``mode``
    "greedy", "sample", or "low" / "high" (the scripted pairs); ``perm`` moves each
    listener's heard words to episode ``perm[e]``'s (None: none moved)."""
    import jax
    import jax.numpy as jnp

    agents = env.agents
    n_actions = [env.action_space(a).n for a in agents]
    obs_dim = max(env.observation_space(a).shape[-1] for a in agents)
    c = controller_constants()

    def pad(o):
        return jnp.concatenate([o, jnp.zeros(o.shape[:-1] + (obs_dim - o.shape[-1],))], -1)

    def move_to(rel, vel):  # protocolscope.games.mpe._controller
        err = rel - c["LEAD"] * vel
        along_x = jnp.abs(err[..., 0]) >= jnp.abs(err[..., 1])
        move = jnp.where(along_x, jnp.where(err[..., 0] > 0, 2, 1),
                         jnp.where(err[..., 1] > 0, 4, 3))
        return jnp.where(jnp.abs(err).max(-1) < c["DEADBAND"], 0, move)

    def scripted(obs, t, informed):
        out = []
        for i, _ in enumerate(agents):
            o = obs[:, i]
            move = jnp.zeros(o.shape[0], dtype=jnp.int32)
            if i in task["movers"]:
                rel = o[:, 2:2 + 2 * N_LANDMARKS].reshape(-1, N_LANDMARKS, 2)
                if informed:  # go to the landmark heard of; nothing heard yet: stay put
                    lo, hi = task["comm"][i]
                    heard = jnp.argmax(o[:, lo:hi], -1).clip(max=N_LANDMARKS - 1)
                    target = rel[jnp.arange(o.shape[0]), heard]
                    target = jnp.where(t == 0, jnp.zeros_like(target), target)
                else:
                    target = rel.mean(1)
                move = move_to(target, o[:, 0:2])
            word = jnp.zeros_like(move)
            if i in task["speakers"] and informed:
                lo, hi = task["colour"]
                word = jnp.argmax(o[:, lo:hi], -1)
            if i in task["speakers"] and i in task["movers"]:
                out.append(move + 5 * word)
            else:
                out.append(word if i in task["speakers"] else move)
        return jnp.stack(out, 1)

    def policy(params, obs, key, greedy):
        pi, _ = network.apply(params, obs)  # (E, n, n_logits)
        probs = jax.nn.softmax(pi.logits, -1)
        acts = []
        for i, n in enumerate(n_actions):  # P(environment action) = sum over its aliases
            p = jnp.stack([probs[:, i, k::n].sum(-1) for k in range(n)], -1)
            acts.append(jnp.argmax(p, -1) if greedy else
                        jax.random.categorical(jax.random.fold_in(key, i), jnp.log(p)))
        return jnp.stack(acts, 1)

    @jax.jit
    def one_step(params, state, obs, key, t, perm, mode_id):
        for i, (lo, hi) in task["comm"].items():  # the shuffle ablation
            obs = obs.at[:, i, lo:hi].set(obs[perm, i, lo:hi])
        acts = jax.lax.switch(mode_id, [
            lambda: policy(params, obs, key, True), lambda: policy(params, obs, key, False),
            lambda: scripted(obs, t, False), lambda: scripted(obs, t, True)])
        actions = {a: acts[:, i] for i, a in enumerate(agents)}
        keys = jax.random.split(key, obs.shape[0])
        new_obs, state, rew, _, _ = jax.vmap(env.step_env)(keys, state, actions)
        team = jnp.stack([rew[a] for a in agents], 1).mean(1)
        return state, jnp.stack([pad(new_obs[a]) for a in agents], 1), acts, team

    def play(params, key, episodes, mode, perm=None):
        mode_id = ["greedy", "sample", "low", "high"].index(mode)
        reset_keys = jax.random.split(key, episodes)
        obs, state = jax.vmap(env.reset)(reset_keys)
        obs = jnp.stack([pad(obs[a]) for a in agents], 1)
        perm = jnp.arange(episodes) if perm is None else perm
        goals = np.asarray(state.goal)
        acts, team = [], []
        for t in range(N_STEPS):
            key, sub = jax.random.split(key)
            state, obs, a, r = one_step(params, state, obs, sub, t, perm, mode_id)
            acts.append(np.asarray(a))
            team.append(np.asarray(r))
        return dict(actions=np.stack(acts, 1), rewards=np.stack(team, 1), goal=goals)

    return play


def words_of(actions: np.ndarray, task: dict) -> np.ndarray:
    """(E, T, n) the word each agent said (0 for an agent that says nothing)."""
    words = np.zeros_like(actions)
    for i in task["speakers"]:
        words[..., i] = actions[..., i] // 5 if i in task["movers"] else actions[..., i]
    return words


def _source_version() -> str:
    """protocolscope's version (the installed one's metadata is not in this environment)."""
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    return next((line.split("=", 1)[1].strip().strip('"') for line in text.splitlines()
                 if line.startswith("version")), "unknown")


def run(args: argparse.Namespace) -> int:
    import importlib.util

    if importlib.util.find_spec("jaxmarl") is None:
        print("jaxmarl_ippo: skipped: jaxmarl is not importable (pip install jaxmarl==0.2.0 "
              "distrax pyyaml, in a virtualenv of its own)")
        return 0
    from importlib.metadata import version

    import jax
    import jax.numpy as jnp
    import jaxmarl

    module, done, stubbed = load_ippo(args.ippo)
    print(f"CPU: {cpu_name()}; jax {jax.__version__}, jaxmarl {version('jaxmarl')}")
    for what in done:
        print(f"patched: {what}")
    if stubbed:
        print(f"stubbed (only JaxMARL's main uses them): {', '.join(stubbed)}")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SystemExit(
            f"jaxmarl_ippo: error: cannot create --out {args.out}: {exc.strerror}") from None
    record: dict = {"seeds": args.seeds, "timesteps": args.timesteps, "patches": done,
                    "stubbed": stubbed, "ippo_file": str(args.ippo), "cpu": cpu_name(),
                    "jax": jax.__version__, "jaxmarl": version("jaxmarl"),
                    "protocolscope": _source_version(), "games": {}}
    try:
        record["git_revision"] = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
            text=True).stdout.strip()
    except OSError:
        record["git_revision"] = None
    for game in args.games:
        task = TASKS[game]
        config = ippo_config(args.ippo, task["env"], args.timesteps)
        train = jax.jit(jax.vmap(module.make_train(dict(config))))
        keys = jnp.stack([jax.random.PRNGKey(s) for s in args.seeds])
        t0 = time.perf_counter()
        compiled = train.lower(keys).compile()
        compile_s = time.perf_counter() - t0
        out = jax.block_until_ready(compiled(keys))
        wall = time.perf_counter() - t0
        updates = int(config["TOTAL_TIMESTEPS"] // config["NUM_STEPS"] // config["NUM_ENVS"])
        steps = updates * config["NUM_STEPS"] * config["NUM_ENVS"]
        curve = np.asarray(out["metrics"]["returned_episode_returns"])  # (S, updates)
        print(f"{game}: {len(args.seeds)} seeds x {steps:,} environment steps in {wall:.0f} s "
              f"({compile_s:.0f} s compiling): {steps * len(args.seeds) / wall:,.0f} steps/s "
              "in all", flush=True)
        env = jaxmarl.make(task["env"])
        n_logits = max(env.action_space(a).n for a in env.agents)
        network = module.ActorCritic(n_logits, activation=config["ACTIVATION"])
        play = make_player(env, task, network)
        test_key = jax.random.PRNGKey(TEST_KEY)
        any_params = jax.tree.map(lambda x: x[0], out["runner_state"][0].params)
        low = play(any_params, test_key, TEST_EPISODES, "low")["rewards"].sum(1)
        high = play(any_params, test_key, TEST_EPISODES, "high")["rewards"].sum(1)
        perm = np.random.default_rng(TEST_KEY).permutation(TEST_EPISODES)
        record["games"][game] = {"config": config, "updates": updates, "env_steps": steps,
                                 "wall_s": wall, "compile_s": compile_s,
                                 "reference_low": float(low.mean()),
                                 "reference_high": float(high.mean())}
        for s_i, seed in enumerate(args.seeds):
            params = jax.tree.map(lambda x, s_i=s_i: x[s_i], out["runner_state"][0].params)
            greedy = play(params, test_key, TEST_EPISODES, "greedy")
            shuffled = play(params, test_key, TEST_EPISODES, "greedy", jnp.asarray(perm))
            sampled = play(params, jax.random.PRNGKey(SAMPLED_KEY), SAMPLED_EPISODES, "sample")
            np.savez_compressed(
                args.out / f"{game}_s{seed}.npz", greedy_return=greedy["rewards"].sum(1),
                shuffled_return=shuffled["rewards"].sum(1), low_return=low, high_return=high,
                sampled_words=words_of(sampled["actions"], task),
                sampled_goal=sampled["goal"], sampled_rewards=sampled["rewards"],
                train_curve=curve[s_i])
            norm = (greedy["rewards"].sum(1).mean() - low.mean()) / (high.mean() - low.mean())
            print(f"  seed {seed}: greedy return {greedy['rewards'].sum(1).mean():.3f} "
                  f"(normalised {norm:.3f} on JaxMARL's references {low.mean():.3f} / "
                  f"{high.mean():.3f}); training return at the end {curve[s_i, -1]:.3f}",
                  flush=True)
    tmp = args.out / "run.json.tmp"
    tmp.write_text(json.dumps(record, indent=2, default=str), encoding="utf-8")
    tmp.replace(args.out / "run.json")
    return 0


# ------------------------------------------------------------------------------ collect
def episodes_of(data: dict, task: dict):
    """The sampled episodes as a protocolscope record: who hears whom, what each speaker
    sees (its meaning: the goal colour of the agent it speaks to)."""
    from protocolscope import Episodes

    words = data["sampled_words"]
    e, t, n = words.shape
    received_from = np.full((e, t, n), -1)
    for i, j in task["hears"].items():
        received_from[:, 1:, i] = j
    goal = data["sampled_goal"]
    seen = np.full((e, n), -1)
    for i in task["speakers"]:
        seen[:, i] = goal if goal.ndim == 1 else goal[:, (i + 1) % n]
    # the step as a feature, as protocolscope's MPE records have it: one sample per heard
    # word (resolve_unit's "step"), not one code word an episode
    step = np.broadcast_to(np.arange(t)[None, :, None], (e, t, n))
    return Episodes.from_arrays(words, rewards=data["sampled_rewards"],
                                received_from=received_from,
                                features={"goal": seen, "step": step},
                                vocab_size=task["vocab"], method="jaxmarl-ippo")


def collect(args: argparse.Namespace) -> int:
    from mpe_scratch import TABLE, merge_rows

    from protocolscope.analysis import message_state_information, shuffle_test

    try:
        record = json.loads((args.out / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SystemExit(f"jaxmarl_ippo: error: no readable {args.out}/run.json: {exc}") from None
    rows = {}
    for game, info in record["games"].items():
        task = TASKS[game]
        low, high = info["reference_low"], info["reference_high"]
        for seed in record["seeds"]:
            data = dict(np.load(args.out / f"{game}_s{seed}.npz"))
            greedy, shuffled = data["greedy_return"], data["shuffled_return"]
            mi = message_state_information(episodes_of(data, task), state="goal")
            formed, drop, _ = shuffle_test(greedy, shuffled, high - low)
            name = f"jaxmarl_ippo_{game}_s{seed}"
            rows[name] = {
                "run": name, "config": f"jaxmarl_ippo_{game}", "game": game, "seed": seed,
                "epochs": info["updates"],
                "normalised": (float(greedy.mean()) - low) / (high - low),
                "env_return": float(greedy.mean()), "drop": drop, "bits": mi.mi_bits,
                "bits_baseline": mi.baseline_mean_bits,
                "formed": "yes" if formed else "no", "wall_s": info["wall_s"],
                # the seeds trained together, so a run's rate is its steps over their wall
                "env_steps_per_s": info["env_steps"] / info["wall_s"]}
            print(f"{name}: normalised {rows[name]['normalised']:.3f}, return "
                  f"{rows[name]['env_return']:.3f}, drop {drop:.3f}, {mi.mi_bits:.3f} bits")
    merge_rows(rows, args.table or TABLE)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="step", required=True)
    r = sub.add_parser("run", help="train and play (needs jax and jaxmarl)")
    r.add_argument("--ippo", type=Path, required=True,
                   help="your copy of JaxMARL's baselines/IPPO/ippo_ff_mpe.py")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--games", nargs="+", choices=sorted(TASKS), default=sorted(TASKS)[::-1])
    r.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    r.add_argument("--timesteps", type=int, default=10_000_000,
                   help="environment steps a run (default: the issue's 10 million)")
    c = sub.add_parser("collect", help="the table's rows (needs protocolscope)")
    c.add_argument("out", type=Path)
    c.add_argument("--table", type=Path, default=None,
                   help="the table to merge the rows into (analysis/results/mpe_scratch.csv)")
    args = parser.parse_args(argv)
    return run(args) if args.step == "run" else collect(args)


if __name__ == "__main__":
    sys.exit(main())
