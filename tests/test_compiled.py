"""The compiled epoch (protocolscope.training.compiled, ``--compile``) is the eager epoch's
computation: the same losses within float rounding, on every game and learning rule,
for single runs and populations; training with it, resuming across it, and its errors.

Most cases compile with the ``aot_eager`` backend (the same whole-epoch capture and
AOTAutograd backward graph as training's ``inductor``, without generating C++); one case
runs inductor itself (docs/performance.md, "The compiled epoch")."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from protocolscope import TrainConfig, train
from protocolscope.errors import ProtocolscopeError
from protocolscope.runs.rundir import read_metrics
from protocolscope.training import compiled as compiled_module
from protocolscope.training.learner import Learner

#: compiled against eager loss, relative: the compiled batch norm is written out as
#: elementwise operations (cnet._batch_norm_ops), which rounds differently; measured
#: up to 2.4e-7 absolute on losses of order 1 over 30 Switch updates
RTOL, ATOL = 1e-5, 1e-6


@pytest.fixture(autouse=True)
def _aot_eager(monkeypatch):
    monkeypatch.setattr(compiled_module, "BACKEND", "aot_eager")
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def _losses(configs, compile_: bool, epochs: int = 2, backend: str | None = None):
    game = configs[0].make_game()
    learner = Learner(configs if len(configs) > 1 else configs[0], game)
    if compile_:
        learner.compiled = compiled_module.compile_learner(learner, backend=backend)
    gens = [torch.Generator().manual_seed(100 + c.seed) for c in configs]
    out = []
    for epoch in range(epochs):
        losses, rewards = learner.train_epoch(gens[0] if len(gens) == 1 else gens, epoch)
        out.append(torch.cat([losses.reshape(-1), rewards.reshape(-1)]))
    return torch.stack(out)


CASES = [  # (game, method, members, options): every rule, every game, populations
    ("parity", "dial", 1, {}),
    ("parity", "rial", 2, {}),
    ("parity", "nocomm", 1, {}),
    ("parity", "pg", 1, {}),
    ("parity", "gumbel", 2, {}),
    ("switch", "dial", 2, {"n_agents": 3, "share_parameters": False}),
    ("switch", "rial", 1, {"n_agents": 3}),
    ("multi-step", "dial", 2, {}),
    ("colour-digit", "rial", 2, {"target_bn": "initial", "pixel_scale": 255.0,
                                 "target_update": 1,  # the original's target, synced
                                 "rial_receiver": "one-hot"}),  # and its receiver
    ("lewis", "pg", 2, {}),
]


@pytest.mark.parametrize("game,method,members,options", CASES)
def test_compiled_losses_equal_eager_over_updates(game, method, members, options):
    configs = [TrainConfig(game=game, method=method, seed=s, batch_size=8, **options)
               for s in range(members)]
    torch.testing.assert_close(_losses(configs, True), _losses(configs, False),
                               rtol=RTOL, atol=ATOL)


#: the PPO rules (several optimiser steps an epoch: compiled replays and steps,
#: compiled.CompiledSteps), populations, the central critic, the torch MPE engine
PPO_CASES = [
    ("switch", "ppo", 2, {}),
    ("lewis", "ppo-words", 1, {"ppo_minibatches": 3}),  # minibatches of 3, 3 and 2
    ("parity", "ppo-nocomm", 1, {}),
    ("colour-digit", "ppo", 2, {"critic": "central"}),
    ("mpe-speaker-listener", "ppo", 1, {"game_params": {"engine": "torch"}}),
]


@pytest.mark.parametrize("game,method,members,options", PPO_CASES)
def test_compiled_ppo_equals_eager_over_an_epoch(game, method, members, options):
    # one epoch is 8 optimiser steps; from the next epoch on, eager itself moves by 2.5e-3
    # relative when its weights are perturbed by 1e-7 (colour-digit, central critic,
    # population of 2: RMSProp's first steps blow up rounding), so one epoch is compared
    configs = [TrainConfig(game=game, method=method, seed=s, batch_size=8, **options)
               for s in range(members)]
    torch.testing.assert_close(_losses(configs, True, epochs=1),
                               _losses(configs, False, epochs=1), rtol=RTOL, atol=ATOL)


def test_the_optimiser_step_stays_compiled_past_the_ninth_learner():
    # a process's ninth compiled learner of one method failed with FailOnRecompileLimitHit
    # while the learners shared the epoch's code object (compiled._own_code: the process
    # then exits non-zero); torch.optim's step is a frame of its own (it breaks the graph on
    # purpose), shared by every learner, and past the limit it ran eagerly, with dynamo's
    # warning on stderr (compiled.STEP_RECOMPILE_LIMIT); a fresh process reads both
    import subprocess
    import sys

    script = (
        "import torch\n"
        "from protocolscope.config import TrainConfig\n"
        "from protocolscope.training.learner import Learner\n"
        "from protocolscope.training import compiled as cm\n"
        "cm.BACKEND = 'aot_eager'\n"
        "for k in range(torch._dynamo.config.recompile_limit + 2):\n"
        "    cfg = TrainConfig(game='parity', seed=k, batch_size=2 + k, hidden=8)\n"
        "    learner = Learner(cfg, cfg.make_game())\n"
        "    learner.compiled = cm.compile_learner(learner)\n"
        "    learner.train_epoch(torch.Generator().manual_seed(k), 0)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr
    assert "recompile_limit" not in done.stderr


def test_a_game_registered_from_outside_compiles():
    from protocolscope.games import GAMES, register
    from tests.test_extending import CopyBit

    register(CopyBit)
    try:
        configs = [TrainConfig(game="copy-bit", method="dial", seed=0, batch_size=8)]
        torch.testing.assert_close(_losses(configs, True), _losses(configs, False),
                                   rtol=RTOL, atol=ATOL)
    finally:
        GAMES._games.pop(CopyBit.name, None)


def test_inductor_agrees_with_eager_and_with_itself():
    """The C++ kernels training uses: the same numbers twice (the second compile is read
    from inductor's cache), and eager's within RTOL."""
    configs = [TrainConfig(game="parity", method="dial", seed=0, batch_size=8, hidden=16)]
    first = _losses(configs, True, backend="inductor")
    second = _losses(configs, True, backend="inductor")
    assert torch.equal(first, second)
    torch.testing.assert_close(first, _losses(configs, False), rtol=RTOL, atol=ATOL)


def _run(tmp_path, name, **fields):
    cfg = TrainConfig(game="parity", batch_size=8, eval_every=10, eval_episodes=64,
                      **fields)
    return train(cfg, tmp_path / name, quiet=True)


def test_a_compiled_run_follows_the_eager_curve_and_records_compile(tmp_path):
    _run(tmp_path, "eager", epochs=30)
    _run(tmp_path, "compiled", epochs=30, compile=True)
    eager = read_metrics(tmp_path / "eager" / "metrics.csv")
    compiled = read_metrics(tmp_path / "compiled" / "metrics.csv")
    for a, b in zip(eager, compiled, strict=True):
        assert a["epoch"] == b["epoch"]
        assert a["test_reward"] == pytest.approx(b["test_reward"], abs=1e-6)
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-4)
    saved = json.loads((tmp_path / "compiled" / "config.json").read_text())
    assert saved["compile"] is True


def test_resume_across_eager_and_compiled_segments(tmp_path):
    _run(tmp_path, "whole", epochs=40)
    _run(tmp_path, "parts", epochs=20)
    cfg = TrainConfig(game="parity", batch_size=8, eval_every=10, eval_episodes=64,
                      epochs=40, compile=True)
    train(cfg, tmp_path / "parts", resume=True, quiet=True)
    whole = read_metrics(tmp_path / "whole" / "metrics.csv")
    parts = read_metrics(tmp_path / "parts" / "metrics.csv")
    assert [r["epoch"] for r in parts] == [r["epoch"] for r in whole]
    for a, b in zip(whole, parts, strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-4)
    # and back: a compiled run resumed eagerly
    train(dataclasses.replace(cfg, epochs=50, compile=False), tmp_path / "parts",
          resume=True, quiet=True)
    assert read_metrics(tmp_path / "parts" / "metrics.csv")[-1]["epoch"] == 50


def test_a_compiled_ppo_run_resumes_into_its_own_curve(tmp_path):
    # an eager first sitting, a compiled second: the same episodes (the collection is
    # eager in both), the evaluations of the run trained eagerly throughout
    cfg = TrainConfig(game="parity", method="ppo", batch_size=8, eval_every=5,
                      eval_episodes=64, epochs=10)
    whole = train(cfg, tmp_path / "whole", quiet=True)
    train(dataclasses.replace(cfg, epochs=5), tmp_path / "parts", quiet=True)
    parts = train(dataclasses.replace(cfg, compile=True), tmp_path / "parts", resume=True,
                  quiet=True)
    assert [r["epoch"] for r in parts.history] == [r["epoch"] for r in whole.history]
    assert parts.history[0]["test_reward"] == whole.history[0]["test_reward"]
    assert parts.history[-1]["loss"] == pytest.approx(whole.history[-1]["loss"], rel=1e-3)


def test_a_python_environment_game_is_refused_in_one_line():
    pytest.importorskip("mpe2")
    cfg = TrainConfig(game="mpe-speaker-listener", compile=True)
    with pytest.raises(ProtocolscopeError, match="cannot be compiled"):
        Learner(cfg, cfg.make_game())


def test_a_sweep_spec_compiles_its_populations(tmp_path):
    """``compile = true`` in a spec: each population of seeds is one compiled Learner."""
    from protocolscope.sweep import RunTask, group_populations, load_spec
    from protocolscope.sweep.worker import run_population

    spec_file = tmp_path / "spec.toml"
    spec_file.write_text('[base]\ngame = "parity"\nhidden = 8\nepochs = 4\neval_every = 2\n'
                         'eval_episodes = 16\ncompile = true\n[grid]\nseed = [0, 1]\n')
    spec = load_spec(spec_file)
    runs = [RunTask(name=r.name, config=r.config.to_dict(), out=str(tmp_path / r.name))
            for r in spec.runs]
    (task,) = group_populations(runs, workers=1)
    assert task.is_population and all(r.config["compile"] for r in task.runs)
    results = run_population(task)
    assert [r.status for r in results] == ["done", "done"], results
    for run in spec.runs:
        assert json.loads((tmp_path / run.name / "config.json").read_text())["compile"]
        assert read_metrics(tmp_path / run.name / "metrics.csv")[-1]["epoch"] == 4


def test_a_game_that_cannot_be_one_graph_is_refused_in_one_line():
    """A step that branches on a tensor's value (Python control flow) breaks the graph."""
    from protocolscope.games import make_game

    base = make_game("parity")

    class Branchy(type(base)):
        def step(self, batch, t, actions, messages):
            reward, done = super().step(batch, t, actions, messages)
            if float(reward.sum()) > 1e9:  # data-dependent: no single graph
                reward = reward * 2
            return reward, done

    cfg = TrainConfig(game="parity", batch_size=8, compile=True)
    learner = Learner(cfg, Branchy())
    with pytest.raises(ProtocolscopeError, match="cannot be compiled as one graph"):
        learner.train_epoch(torch.Generator().manual_seed(0), 0)


def test_the_rial_one_hot_receiver_runs_under_inductors_cpp_wrapper():
    # 2 ** arange(bits) compiled to a C++-wrapper call of aten's int64 pow.Scalar that
    # failed at run time ("aoti_torch_cpu_pow_Scalar ... API call failed"): every
    # multi-step RIAL run of --preset original --compile (cnet.message_features)
    cfg = TrainConfig(game="multi-step", method="rial", rial_receiver="one-hot", batch_size=4)
    net = Learner(cfg, cfg.make_game()).net
    fn = torch.compile(net.message_features, backend="inductor", dynamic=False,
                       options=compiled_module.INDUCTOR_OPTIONS)
    bits = torch.randint(0, 2, (4, 2, net.spec.message_bits)).float()
    torch.testing.assert_close(fn(bits, 1), net.message_features(bits, 1))
