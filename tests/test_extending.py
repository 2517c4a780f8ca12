"""A game from one file: defined here, registered, trained, sampled, analysed, evaluated and
played through the PettingZoo env; the registry; the Lewis game (docs/extending.md)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor

from protocolscope import TrainConfig, evaluate, load_checkpoint, sample_episodes, train
from protocolscope.analysis import (
    causal_influence,
    message_ablation,
    message_state_information,
    protocol_metrics,
)
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.play import random_policy_reward
from protocolscope.games import GAMES, Game, GameBatch, make_game, register
from protocolscope.games.base import sample_legal


class CopyBit(Game):
    """The smallest game that needs a message, with nothing but its rules: agent 0 sees a
    bit and speaks at step 0; agent 1 sees nothing (observation 2), hears it at step 1 and
    is paid 1 for saying the bit."""

    name = "copy-bit"
    description = "Agent 1 must say the bit only agent 0 sees."
    options = ()
    n_agents, n_steps, n_actions, message_bits = 2, 2, 2, 1
    obs_kind, obs_size = "discrete", 3

    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train"
              ) -> GameBatch:
        batch = self._new_batch(batch_size, generator, split)
        batch.state["bit"] = torch.randint(0, 2, (batch_size,), generator=generator)
        return batch

    def observe(self, batch: GameBatch, t: int) -> Tensor:
        return torch.stack([batch.state["bit"], torch.full_like(batch.state["bit"], 2)], 1)

    def receive(self, batch: GameBatch, t: int, sent: Tensor | None) -> Tensor:
        if t == 0 or sent is None:
            return torch.zeros(batch.size, 2, 1)
        return torch.stack([torch.zeros_like(sent[:, 0]), sent[:, 0]], dim=1)

    def action_mask(self, batch: GameBatch, t: int) -> Tensor:
        mask = torch.zeros(batch.size, 2, 2, dtype=torch.bool)
        mask[..., 0] = True
        mask[:, 1, 1] = t == 1
        return mask

    def step(self, batch: GameBatch, t: int, actions: Tensor, messages: Tensor | None = None
             ) -> tuple[Tensor, Tensor]:
        reward = ((actions[:, 1] == batch.state["bit"]).float() if t == 1
                  else torch.zeros(batch.size))
        terminal = torch.full((batch.size,), t == 1) & ~batch.done
        batch.done = batch.done | terminal
        return reward, terminal

    def oracle_reward(self) -> float:
        return 1.0


if __name__.startswith("protocolscope_games_"):  # imported through PROTOCOLSCOPE_GAMES
    register(CopyBit)  # the one line a game file needs
FILE = Path(__file__).resolve()
REPO = FILE.parent.parent


@pytest.fixture(scope="module", autouse=True)
def registered():
    """CopyBit is registered while this module's tests run (the other test files see the
    built-in games only)."""
    register(CopyBit)
    yield
    GAMES._games.pop(CopyBit.name, None)


@pytest.fixture(scope="module")
def run(tmp_path_factory, registered) -> Path:
    # DIAL, seed 0: 1.000 from epoch 200 on, in 3 s (measured; hidden 16 stays at 0.55
    # for 600 epochs)
    out = tmp_path_factory.mktemp("copy") / "run"
    cfg = TrainConfig(game="copy-bit", hidden=32, epochs=400, eval_every=100,
                      eval_episodes=200)
    train(cfg, out, quiet=True)
    return out


def test_a_registered_game_trains_and_evaluates(run):
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert evaluate(ckpt, episodes=500)["normalised_reward"] == 1.0


def test_its_episodes_describe_it_with_the_defaults(run):
    ep = sample_episodes(load_checkpoint(run / "checkpoint.pt"), n_episodes=300)
    assert ep.received_from[:, 1].tolist() == [[-1, 0]] * 300  # Game.heard, from receive
    assert not (ep.received_from[:, 0] >= 0).any()
    assert ep.meaning == "observation" and sorted(ep.state) == ["bit"]
    assert np.array_equal(ep.features["observation"][:, 0, 0], ep.state["bit"])
    info = message_state_information(ep)
    assert info.state == "observation" and info.mi_bits == pytest.approx(1.0, abs=0.01)
    metrics = protocol_metrics(ep).results
    assert metrics["signalling_information[observation]"].value == pytest.approx(1.0, abs=0.01)


def test_the_causal_analyses_see_its_listener(run):
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert causal_influence(ckpt, n_episodes=200, policy="greedy").cic_bits > 0.9
    assert message_ablation(ckpt, "zero", n_episodes=200).drop > 0.3


@pytest.mark.parametrize("method", ["pg", "gumbel"])
def test_the_new_learning_rules_learn_it_and_the_analyses_read_them(tmp_path, registered,
                                                                    method):
    """pg and gumbel on CopyBit, lr 2e-3, seed 0: measured, pg is at 1.0 from epoch 100,
    gumbel from epoch 400; CIC 1.0 bit and a 0.50 / 0.50 drop with the channel zeroed."""
    cfg = TrainConfig(game="copy-bit", method=method, hidden=32, epochs=400, eval_every=100,
                      eval_episodes=200, lr=2e-3)
    train(cfg, tmp_path / "run", quiet=True)
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert evaluate(ckpt, episodes=500)["normalised_reward"] >= 0.9
    assert causal_influence(ckpt, n_episodes=200, policy="greedy").cic_bits > 0.9
    assert message_ablation(ckpt, "zero", n_episodes=200).drop > 0.3


def test_the_command_line_works_for_it(run, tmp_path, capsys):
    ckpt = str(run / "checkpoint.pt")
    assert main(["games"]) == 0 and "copy-bit: Agent 1 must say" in capsys.readouterr().out
    assert main(["evaluate", ckpt, "--episodes", "100"]) == 0
    assert json.loads(capsys.readouterr().out)["normalised_reward"] == 1.0
    assert main(["sample", ckpt, "--episodes", "50", "--out", str(tmp_path / "e.npz")]) == 0
    assert main(["analyze", ckpt, "--out", str(tmp_path / "a"), "--episodes", "200",
                 "--no-report"]) == 0
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert metrics["mutual_information"]["state"] == "observation"
    assert "P(message | observation)" in (tmp_path / "a" / "protocol.txt").read_text()
    assert main(["train", "copy-bit", "--epochs", "2", "--eval-every", "2", "--hidden", "8",
                 "--eval-episodes", "10", "--out", str(tmp_path / "t"), "--quiet"]) == 0


def test_the_pettingzoo_env_plays_it(run):
    pettingzoo = pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    from protocolscope.interop.agents import play_decentralised
    from protocolscope.interop.pettingzoo_env import parallel_env

    assert pettingzoo is not None
    parallel_api_test(parallel_env("copy-bit"), num_cycles=4)
    played = play_decentralised(load_checkpoint(run / "checkpoint.pt"), n_episodes=20)
    assert played["normalised_reward"] == 1.0


def test_a_checkpoint_needs_its_game_registered(run, monkeypatch):
    monkeypatch.delitem(GAMES._games, "copy-bit")
    with pytest.raises(ProtocolscopeError, match="unknown game 'copy-bit'.*registered first"):
        load_checkpoint(run / "checkpoint.pt")
    register(CopyBit)  # registered again (a new process importing this file): it loads
    assert load_checkpoint(run / "checkpoint.pt").game.name == "copy-bit"


def test_the_cli_finds_a_one_file_game_through_the_environment(run):
    env = {**os.environ, "PROTOCOLSCOPE_GAMES": str(FILE)}
    cmd = [sys.executable, "-m", "protocolscope.cli", "evaluate", str(run / "checkpoint.pt"),
           "--episodes", "20"]
    found = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=REPO, timeout=120)
    assert found.returncode == 0, found.stderr
    assert json.loads(found.stdout)["normalised_reward"] == 1.0
    env.pop("PROTOCOLSCOPE_GAMES")
    lost = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=REPO, timeout=120)
    assert lost.returncode != 0 and lost.stderr.count("\n") == 1
    assert "unknown game 'copy-bit'" in lost.stderr and "Traceback" not in lost.stderr


def test_registering_refuses_what_is_not_a_game_and_taken_names():
    with pytest.raises(ProtocolscopeError, match="subclass of protocolscope.games.Game"):
        register(int)  # type: ignore[arg-type]

    class Nameless(CopyBit):
        name = ""

    with pytest.raises(ProtocolscopeError, match="class attribute `name`"):
        register(Nameless)

    class Impostor(CopyBit):
        pass

    with pytest.raises(ProtocolscopeError, match="'copy-bit' is taken"):
        register(Impostor)
    assert GAMES["copy-bit"] is CopyBit


def test_an_entry_point_registers_a_game(tmp_path, monkeypatch):
    (tmp_path / "plug_game.py").write_text(
        "from protocolscope.games.parity import Parity\n\n\n"
        "class Plugged(Parity):\n    name = 'plugged'\n")
    dist = tmp_path / "plug_game-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: plug-game\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[protocolscope.games]\nplugged = plug_game:Plugged\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(GAMES, "_entry_points_read", False)
    monkeypatch.setattr(GAMES, "_games", dict(GAMES._games))
    assert make_game("plugged").oracle_reward() == 1.0


# --- the Lewis game ---------------------------------------------------------------------------


@pytest.mark.parametrize("n_objects,bits", [(4, 2), (8, 3), (5, 1)])
def test_lewis_rewards_the_oracle_exactly(n_objects, bits):
    """A listener that knows the object gets 1; the best protocol gets min(1, 2**bits / N)
    (objects beyond the 2**bits named ones are guessed as object 0); no message 1 / N."""
    game = make_game("lewis", n_objects=n_objects, message_bits=bits)
    gen = torch.Generator().manual_seed(0)
    batch = game.reset(4000, gen)
    game.step(batch, 0, torch.zeros(4000, 2, dtype=torch.long))
    obj = batch.state["object"]
    oracle, _ = game.step(batch, 1, torch.stack([torch.zeros_like(obj), obj], dim=1))
    assert oracle.mean().item() == game.oracle_reward() == 1.0
    named = torch.where(obj < 2**bits, obj, 0)
    best = game.reset(4000, torch.Generator().manual_seed(0))
    game.step(best, 0, torch.zeros(4000, 2, dtype=torch.long))
    reward, terminal = game.step(best, 1, torch.stack([torch.zeros_like(obj), named], 1))
    expected = ((obj < 2**bits) | (obj == 0)).float().mean().item()
    assert reward.mean().item() == pytest.approx(expected) and terminal.all()
    assert random_policy_reward(game, 20000) == pytest.approx(1 / n_objects, abs=0.015)


def test_lewis_masks_and_routes():
    game = make_game("lewis", n_objects=6, message_bits=3)
    batch = game.reset(16, torch.Generator().manual_seed(1))
    assert not game.action_mask(batch, 0)[..., 1:].any()
    assert game.action_mask(batch, 1)[:, 1].all() and not game.action_mask(batch, 1)[:, 0, 1:].any()
    sent = torch.rand(16, 2, 3)
    assert torch.equal(game.receive(batch, 1, sent)[:, 1], sent[:, 0])
    assert game.observe(batch, 0)[:, 1].eq(6).all()
    actions = sample_legal(game.action_mask(batch, 1), torch.Generator().manual_seed(2))
    assert actions[:, 0].eq(0).all()
    with pytest.raises(ProtocolscopeError, match="lewis: n_objects must be"):
        make_game("lewis", n_objects=1)


@pytest.mark.parametrize("name", sorted(GAMES))
def test_heard_agrees_with_the_routing_from_the_state(name):
    """Game.heard (recorded by rollouts) and Game.received_from (records without a rollout)
    say the same for every registered game that has both."""
    if name.startswith("mpe-"):
        pytest.importorskip("mpe2", reason="pip install 'protocolscope[mpe]'")
    game = make_game(name, **({"n_steps": 3} if name == "multi-step" else {}))
    batch = game.reset(32, torch.Generator().manual_seed(3), split="test")
    alive = np.ones((32, game.n_steps), dtype=bool)
    state = {k: v.numpy() for k, v in game.record_state(batch).items()}
    routing = game.received_from(state, alive, game.n_agents)
    if routing is None:
        pytest.skip(f"{name} derives no routing from its state")
    heard = torch.stack([game.heard(batch, t) for t in range(game.n_steps)], dim=1).numpy()
    from_heard = np.where(heard.any(-1), heard.argmax(-1), -1)
    assert np.array_equal(routing, from_heard)


def test_a_broken_games_variable_is_one_line_every_time(tmp_path, monkeypatch, capsys):
    broken = tmp_path / "broken_game.py"
    broken.write_text("raise RuntimeError('boom')\n")
    monkeypatch.setenv("PROTOCOLSCOPE_GAMES", str(broken))
    monkeypatch.setattr(GAMES, "_entry_points_read", False)
    for _ in range(2):  # the registry does not forget the failure after the first try
        assert main(["games"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "does not import (RuntimeError: boom)" in err[0]
    monkeypatch.setenv("PROTOCOLSCOPE_GAMES", "")
    monkeypatch.setattr(GAMES, "_entry_points_read", False)
    assert "lewis" in list(GAMES)
