"""Cross-play between runs (protocolscope.analysis.crossplay; `protocolscope crossplay`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import protocolscope as ps
from protocolscope.analysis.crossplay import cross_play
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.policy import Policy

TRAINED = Path(__file__).resolve().parents[1] / "trained"


class ScriptedLewis:
    """A speaker that sends word ``code[object]`` on a bit channel and a listener that
    decodes it with the inverse code: a perfect protocol under any relabelling."""

    def __init__(self, game, code):
        self.game, self.code = game, torch.as_tensor(code)
        self.decode = torch.argsort(self.code)

    def __call__(self, obs, heard, prev_action, state, prev_message, task, step=0):
        b, n = prev_action.shape
        bits = self.game.message_bits
        shifts = torch.arange(bits)
        word = self.code[obs[:, 0].clamp(max=self.game.n_objects - 1)]
        m = torch.zeros(b, n, bits)
        m[:, 0] = ((word.unsqueeze(-1) >> shifts) & 1).float() * 2 - 1  # +-1 about 0
        heard_word = (heard[:, 1].round().long() << shifts).sum(-1)
        q = torch.zeros(b, n, self.game.n_actions)
        q[torch.arange(b), 1, self.decode[heard_word]] = 1.0
        return q, m, None


def _lewis(code):
    game = ps.make_game("lewis")  # 4 objects, 2 bits
    return Policy(actor=ScriptedLewis(game, code), game=game, method="dial")


def test_a_run_with_itself_plays_its_evaluation():
    ckpt = ps.load_checkpoint(TRAINED / "switch3_dial" / "checkpoint.pt")
    result = cross_play([ckpt, ckpt], names=["a", "b"], n_episodes=300, seed=5)
    own = ps.evaluate(ckpt, episodes=300, seed=5)["normalised_reward"]
    assert result.raw == pytest.approx(own, abs=1e-6)  # every entry: one network plays all
    assert result.pairing == "one agent" and result.clusters() == [["a", "b"]]
    assert "Cross-play" in str(result) and "a -&gt; b" in result._repr_html_()


def test_a_relabelled_protocol_scores_low_raw_and_full_after_relabelling():
    plain, shuffled = _lewis([0, 1, 2, 3]), _lewis([2, 3, 1, 0])  # no word keeps its meaning
    result = cross_play([plain, shuffled], names=["plain", "shuffled"], n_episodes=400)
    assert result.pairing == "roles" and result.senders == (0,)
    assert result.raw[0, 0] == result.raw[1, 1] == 1.0
    assert result.raw[0, 1] == result.raw[1, 0] == 0.0
    assert result.permutations[0][1] == (2, 3, 1, 0)  # plain's word u -> shuffled's code[u]
    assert result.relabelled[0, 1] == result.relabelled[1, 0] == 1.0
    assert result.clusters() == [["plain", "shuffled"]]
    summary = result.summary()
    assert summary["cross_play"] == 0.0 and summary["cross_play_relabelled"] == 1.0


def test_different_protocols_stay_apart():
    plain = _lewis([0, 1, 2, 3])

    class Silent(ScriptedLewis):  # the listener ignores the word: always object 0
        def __call__(self, *args, **kwargs):
            q, m, h = super().__call__(*args, **kwargs)
            q[:, 1] = 0.0
            q[:, 1, 0] = 1.0
            return q, m, h

    deaf = Policy(actor=Silent(plain.game, [0, 1, 2, 3]), game=plain.game, method="dial")
    result = cross_play([plain, deaf], names=["plain", "deaf"], n_episodes=400)
    assert result.raw[0, 1] == pytest.approx(0.25, abs=0.06)  # chance: the deaf listener
    assert result.relabelled[0, 1] == pytest.approx(0.25, abs=0.06)
    assert result.clusters() == [["plain"], ["deaf"]]


def test_runs_of_different_games_or_message_heads_are_refused():
    dial = ps.load_checkpoint(TRAINED / "switch3_dial" / "checkpoint.pt")
    with pytest.raises(ProtocolscopeError, match="one game"):
        cross_play([dial, ps.load_checkpoint(TRAINED / "switch4_dial" / "checkpoint.pt")])
    with pytest.raises(ProtocolscopeError, match="message heads of one width"):
        cross_play([dial, ps.load_checkpoint(TRAINED / "switch3_rial" / "checkpoint.pt")])
    with pytest.raises(ProtocolscopeError, match="reads its own previous word"):
        cross_play([ps.load_checkpoint(TRAINED / f"switch3_{m}" / "checkpoint.pt")
                    for m in ("rial", "gumbel")])


def test_the_command_prints_the_matrices_and_refuses_bad_input(tmp_path, capsys):
    run = TRAINED / "switch3_dial"
    assert main(["crossplay", str(run), str(run / "checkpoint.pt"), "--episodes", "100",
                 "--json", "--plot", str(tmp_path / "x.png")]) == 0
    out = capsys.readouterr().out
    assert "After the best relabelling" in out
    data = json.loads(out[out.index("\n{") + 1:])
    assert data["names"] == ["switch3_dial", "switch3_dial (2)"]
    assert (tmp_path / "x.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["crossplay", str(run), str(TRAINED / "lewis_dial")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("protocolscope: error: cross-play needs runs of one game")
    assert err.count("\n") == 1


def test_word_channels_with_a_value_head_cross_play_with_those_without():
    gumbel, pg = (ps.load_checkpoint(TRAINED / f"switch3_{m}" / "checkpoint.pt")
                  for m in ("gumbel", "pg"))  # pg's C-Net has a value output after the words
    result = cross_play([gumbel, pg], n_episodes=100)
    assert result.raw.shape == (2, 2) and 0 <= result.raw.min() <= result.raw.max() <= 1.2
