"""Teaching fresh receivers (protocolscope.training.teach, ``protocolscope teach``)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.games.base import GameBatch
from protocolscope.model.population import stack_networks
from protocolscope.runs.checkpoint import load_checkpoint
from protocolscope.training.loop import EVAL_SEED_OFFSET, evaluate_members
from protocolscope.training.teach import Lesson, Taught, teach

TRAINED = Path(__file__).resolve().parents[1] / "trained"


def _checkpoint(name: str):
    return load_checkpoint(TRAINED / name / "checkpoint.pt")


class _Echo:
    """A game whose receivers hear exactly what was sent (the identity route)."""

    n_agents, message_bits = 2, 2

    def receive(self, batch, t, sent):
        return torch.zeros(batch.size, 2, 2) if sent is None else sent


def _batch(rows: int) -> GameBatch:
    return GameBatch(size=rows, generator=torch.Generator(), done=torch.zeros(rows, dtype=bool))


def _words(bits: torch.Tensor) -> torch.Tensor:
    return (bits.round().long() * torch.tensor([1, 2])).sum(-1)


def test_the_shuffled_lesson_permutes_each_episodes_words_and_keeps_the_permutation():
    """Naive oracle: the word each agent hears is perm_b[word sent], one bijection per
    episode for all its steps; protocol rows hear the words, silent rows zeros."""
    per = 200  # episodes per member; members: protocol, shuffled, nocomm
    lesson = Lesson(_Echo(), ["protocol", "shuffled", "nocomm"], seeds=[3, 3, 3])
    batch = _batch(3 * per)
    gen = torch.Generator().manual_seed(0)
    seen: dict[int, dict[int, int]] = {}
    for t in range(4):
        sent = torch.randint(0, 2, (3 * per, 2, 2), generator=gen).float()
        heard = lesson.receive(batch, t, sent)
        assert torch.equal(heard[:per], sent[:per])
        assert torch.equal(heard[2 * per:], torch.zeros_like(sent[2 * per:]))
        src, dst = _words(sent[per:2 * per]), _words(heard[per:2 * per])
        for b in range(per):
            for a in range(2):
                mapping = seen.setdefault(b, {})
                w, v = int(src[b, a]), int(dst[b, a])
                assert mapping.setdefault(w, v) == v  # fixed within the episode
    for mapping in seen.values():  # a bijection where seen
        assert len(set(mapping.values())) == len(mapping)
    perms = batch.state["lesson_word_map"][per:2 * per]
    assert len({tuple(p.tolist()) for p in perms}) > 10  # drawn per episode
    assert torch.equal(perms.sort(-1).values, torch.arange(4).expand(per, 4))


def test_the_shuffle_flips_real_valued_bits_where_the_new_word_differs():
    lesson = Lesson(_Echo(), ["shuffled"], seeds=[0])
    batch = _batch(50)
    sent = torch.rand(50, 2, 2)
    heard = lesson.receive(batch, 1, sent)
    same = torch.isclose(heard, sent)
    assert torch.all(same | torch.isclose(heard, 1 - sent))
    assert torch.equal(_words(lesson.receive(batch, 1, sent.round())), _words(heard.round()))


def test_a_run_taught_to_itself_plays_as_its_own_evaluation():
    """Taught(copy of the run, the run) is the run: the same scores, episode for episode."""
    for name in ("switch3_dial", "switch3_rial", "colourdigit_dial"):
        ckpt = _checkpoint(name)
        seeds = [ckpt.config.seed + EVAL_SEED_OFFSET]
        own = evaluate_members(ckpt.net, ckpt.config.make_dru(), ckpt.game, ckpt.config.method,
                               200, seeds, "test")
        both = Taught(copy.deepcopy(ckpt.net), stack_networks([copy.deepcopy(ckpt.net)]))
        taught = evaluate_members(both, ckpt.config.make_dru(), ckpt.game, ckpt.config.method,
                                  200, seeds, "test")
        assert taught == own, name


def test_the_lewis_protocol_teaches_and_the_baselines_teach_nothing():
    ckpt = _checkpoint("lewis_dial")
    before = copy.deepcopy(ckpt.net.state_dict())
    result = teach([ckpt], 120, eval_every=20, episodes=400)
    to = result.epochs_to(0.9)
    assert result.conditions == ("protocol", "shuffled", "nocomm")
    assert result.curves.shape == (1, 3, 6)
    assert not np.isnan(to[0, 0]) and result.final[0, 0] >= 0.9 * result.own[0]
    chance = 1 / ckpt.game.n_objects
    for c in (1, 2):  # one message per episode: a per-episode permutation leaves nothing
        assert np.isnan(to[0, c])
        assert result.curves[0, c].max() < chance + 0.1
    # the frozen run is unchanged
    after = ckpt.net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_teaching_is_deterministic_and_pairs_the_conditions():
    ckpt = _checkpoint("lewis_dial")
    a = teach([ckpt], 12, eval_every=6, episodes=50, seed=4)
    b = teach([ckpt], 12, eval_every=6, episodes=50, seed=4)
    assert np.array_equal(a.curves, b.curves) and np.array_equal(a.own, b.own)
    c = teach([ckpt], 12, eval_every=6, episodes=50, seed=5)
    assert not np.array_equal(a.curves, c.curves)


@pytest.mark.parametrize("name", ["switch3_dial", "switch3_rial", "switch3_pg", "switch3_gumbel",
                                  "switch3_dialns", "multistep_dial", "colourdigit_rial",
                                  "parity_dial", "mpe_sl_dial"])
def test_teach_runs_on_every_game_and_learning_rule(name):
    ckpt = _checkpoint(name)
    result = teach([ckpt], 2, eval_every=1, episodes=16)
    assert result.curves.shape == (1, 3, 2)
    assert np.all(np.isfinite(result.curves)) and np.isfinite(result.own).all()
    assert "receivers hear" in str(result)
    data = json.loads(json.dumps(result.to_dict()))
    assert data["meta"]["version"] and "git_revision" in data["meta"]


def test_several_runs_are_taught_side_by_side_as_one_population():
    runs = [_checkpoint("switch3_dialseeds"), _checkpoint("switch3_dialseeds_s1")]
    together = teach(runs, 20, eval_every=5, episodes=100)
    alone = teach(runs[1:], 20, eval_every=5, episodes=100, seed=1)
    assert together.curves.shape == (2, 3, 4)
    # run 1 in the population starts from seed + 1 under every condition, with its own
    # streams: as run 1 taught alone from seed 1
    np.testing.assert_allclose(together.curves[1], alone.curves[0], atol=1e-6)
    assert together.own[1] == pytest.approx(alone.own[0], abs=1e-9)


def test_teach_refuses_bad_input():
    lewis, switch = _checkpoint("lewis_dial"), _checkpoint("switch3_dial")
    with pytest.raises(ProtocolscopeError, match="NoComm run"):
        teach([_checkpoint("switch3_nocomm")], 2)
    with pytest.raises(ProtocolscopeError, match="differ in game"):
        teach([lewis, switch], 2)
    with pytest.raises(ProtocolscopeError, match="differ in method"):
        teach([switch, _checkpoint("switch3_rial")], 2)
    with pytest.raises(ProtocolscopeError, match="epochs must be"):
        teach([lewis], 0)
    with pytest.raises(ProtocolscopeError, match="unknown condition"):
        teach([lewis], 2, conditions=("protocol", "loud"))


def test_the_teach_command_writes_curves_and_refuses_in_one_line(tmp_path, capsys):
    out = tmp_path / "curves.csv"
    assert main(["teach", str(TRAINED / "lewis_dial"), "--epochs", "4", "--eval-every", "2",
                 "--episodes", "20", "--csv", str(out), "--plot", str(tmp_path / "c.png")]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "run,condition,epoch,normalised_reward,own" and len(lines) == 1 + 3 * 2
    assert (tmp_path / "c.png").stat().st_size > 0
    capsys.readouterr()
    assert main(["teach", str(TRAINED / "lewis_dial"), "--epochs", "2",
                 "--conditions", "protocol,loud"]) != 0
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown condition 'loud'" in err
    assert main(["teach", str(TRAINED / "lewis_dial"), "--epochs", "2", "--csv",
                 str(out)]) != 0  # exists, no --overwrite
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize("method,critic", [("ppo", "local"), ("ppo-words", "central")])
def test_teach_takes_ppo_runs(tmp_path, method, critic):
    import protocolscope as ps

    cfg = ps.TrainConfig(game="lewis", method=method, critic=critic, hidden=16, batch_size=8,
                         epochs=2, eval_every=2, eval_episodes=10, valid_episodes=0)
    ps.train(cfg, tmp_path / "run", quiet=True)
    result = teach([load_checkpoint(tmp_path / "run" / "checkpoint.pt")], 2, eval_every=1,
                   episodes=16)
    assert result.curves.shape == (1, 3, 2) and np.isfinite(result.curves).all()
