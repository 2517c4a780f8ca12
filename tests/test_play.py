"""The policy contract and the one play loop (execution.policy, execution.play)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor

from protocolscope import make_game
from protocolscope.analysis import causal_influence, message_ablation
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.play import play, record_episodes
from protocolscope.execution.policy import Intervention, Policy

HERE = Path(__file__).resolve().parent


class CopyingParity:
    """Another trainer's parity agents, as a plain callable (no torch module, no C-Net):
    agent 0 says its bit, agent 1 plays its bit xor what it hears (or its bit alone)."""

    def __init__(self, listens: bool = True) -> None:
        self.listens = listens

    def initial_state(self, batch_size: int) -> tuple:
        return ()

    def repeat_state(self, state: tuple, copies: int) -> tuple:
        return state

    def __call__(self, obs: Tensor, heard: Tensor, prev_action: Tensor, state: tuple,
                 prev_message: Tensor | None, task: None, step: int = 0) -> tuple:
        told = heard[..., 0].round().long() if self.listens else torch.zeros_like(obs)
        scores = 3.0 * torch.nn.functional.one_hot(obs ^ told, 2).float()
        words = (2.0 * obs[:, :1].float() - 1.0).unsqueeze(-1).expand(-1, 2, 1)
        return scores, words, state


def parity_policy(listens: bool = True) -> Policy:
    return Policy(CopyingParity(listens), make_game("parity"), method="dial", name="copying")


def test_a_foreign_policy_plays_and_records() -> None:
    policy = parity_policy()
    trace = play(policy, 64, seed=0, record=True)
    assert float(trace.episode_reward.mean()) == 1.0
    ep = record_episodes(policy, trace, "parity", {"seed": 0})
    assert ep.received_from[:, 1].tolist() == [[-1, 0]] * 64  # agent 1 hears agent 0
    assert ep.meta["feature_specs"][0]["name"] == "bit"  # the game described itself
    assert np.array_equal(ep.received[:, 1, 1, 0], ep.features["bit"][:, 0, 0])


@pytest.mark.parametrize(("mode", "value", "reward"), [
    ("flip", None, -1.0), ("zero", None, 0.0), ("replace", (1.0,), 0.0), ("permute", None, None)])
def test_interventions_change_what_the_listener_hears(mode, value, reward) -> None:
    policy = parity_policy()
    trace = play(policy, 400, seed=1, intervene=Intervention(mode, value=value, seed=2),
                 record=True)
    heard = trace.records["received"][1, :, 1, 0]  # step 1, the listener
    bits = trace.batch.state["bits"][:, 0].float()
    if mode == "flip":
        assert torch.equal(heard, 1 - bits)
    elif mode == "zero":
        assert not heard.any()
    elif mode == "replace":
        assert heard.eq(1).all()
    else:  # the same messages, in another order
        assert sorted(heard.tolist()) == sorted(bits.tolist()) and not torch.equal(heard, bits)
    assert not trace.records["received"][0].any()  # nobody hears at step 0: untouched
    if reward is not None:
        assert float(trace.episode_reward.mean()) == pytest.approx(reward, abs=0.15)


def test_an_intervention_at_other_steps_or_agents_changes_nothing() -> None:
    policy = parity_policy()
    factual = play(policy, 32, seed=3, record=True).records["received"]
    for intervene in (Intervention("flip", steps=[0]), Intervention("flip", agents=[0])):
        assert torch.equal(play(policy, 32, seed=3, record=True,
                                intervene=intervene).records["received"], factual)


def test_an_intervention_is_checked() -> None:
    with pytest.raises(ProtocolscopeError, match="intervention must be one of"):
        Intervention("scramble")
    with pytest.raises(ProtocolscopeError, match="exactly when its mode is 'replace'"):
        Intervention("replace")


def test_causal_influence_and_ablation_of_a_foreign_policy() -> None:
    listening, deaf = parity_policy(True), parity_policy(False)
    assert causal_influence(listening, 200, policy="greedy").cic_bits == 1.0
    assert causal_influence(deaf, 200, policy="greedy").cic_bits == 0.0
    ablated = message_ablation(listening, "zero", 400)
    assert ablated.intact_normalised == 1.0
    assert math.isclose(ablated.ablated_normalised, 0.0, abs_tol=0.15)
    assert message_ablation(deaf, "shuffle", 100).drop == 0.0


def test_the_shipped_checkpoints_play_as_before_the_one_play_loop() -> None:
    """CIC, ablations, evaluation, sampled records, the switch tree, the scripted switch
    policy and the random baseline equal what main computed at 12dc2d8 with its four
    episode loops (tests/play_reference.py; the full set is compared by running it)."""
    import play_reference

    expected = json.loads((HERE / "data" / "play_reference.json").read_text())
    got = json.loads(json.dumps(play_reference.numbers()))
    _assert_same(got, expected, "")


def _assert_same(got, expected, where: str) -> None:
    """Equal, floats within 1e-6 relative: the reference was computed on one CPU, and
    another's kernels round the last bits differently (measured: 5e-9 on CIC bits between
    an AMD EPYC and an Intel Xeon, on the same revision)."""
    if isinstance(expected, dict):
        assert isinstance(got, dict) and set(got) == set(expected), where
        for key in expected:
            _assert_same(got[key], expected[key], f"{where}/{key}")
    elif isinstance(expected, list):
        assert isinstance(got, list) and len(got) == len(expected), where
        for i, (a, b) in enumerate(zip(got, expected, strict=True)):
            _assert_same(a, b, f"{where}[{i}]")
    elif isinstance(expected, float):
        assert got == pytest.approx(expected, rel=1e-6, abs=1e-9), where
    else:
        assert got == expected, where
