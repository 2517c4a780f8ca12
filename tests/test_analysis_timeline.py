"""Protocols over training: formation epochs by hand, and a parity run with snapshots."""

import json
import math

import numpy as np
import pytest

from protocolscope import TrainConfig, train
from protocolscope.analysis.timeline import (
    first_crossing,
    formation_epoch,
    protocol_timeline,
)
from protocolscope.episodes import Episodes
from protocolscope.errors import ProtocolscopeError
from protocolscope.reports.runs import snapshot_paths, snapshot_timeline


def test_formation_epoch_stays_above():
    epochs = [0, 10, 20, 30, 40]
    assert formation_epoch(epochs, [0, 1, 0, 1, 1], 0.5) == 30
    assert first_crossing(epochs, [0, 1, 0, 1, 1], 0.5) == 10
    assert formation_epoch(epochs, [1, 1, 1, 1, 1], 0.5) == 0
    assert formation_epoch(epochs, [1, 1, 1, 1, 0], 0.5) is None
    assert formation_epoch(epochs, [0, np.nan, 1, 1, 1], 0.5) == 20
    assert first_crossing(epochs, [0, 0, 0, 0, 0], 0.5) is None


def _speaker(code: str, e: int = 200, seed: int = 0) -> Episodes:
    """A colour (0..3) speaker: "final" names it, "silent" says 0, "noise" says anything;
    the listener copies what it hears."""
    rng = np.random.default_rng(seed)
    colour = np.repeat(np.arange(4), e // 4)
    said = {"final": colour, "silent": np.zeros(e, dtype=int),
            "noise": rng.integers(0, 4, e)}[code]
    return Episodes.speaker_listener(said, listener_actions=said, features={"colour": colour},
                                     vocab_size=4)


def test_timeline_of_hand_built_records():
    records = [(0, _speaker("silent")), (10, _speaker("noise")), (20, _speaker("final", seed=1)),
               (30, _speaker("final", seed=2)), (40, _speaker("final", seed=3))]
    tl = protocol_timeline(records[::-1], n_shuffles=5)  # any order
    assert tl.epochs.tolist() == [0, 10, 20, 30, 40]
    assert tl.formed_epoch == 20 and tl.stability == pytest.approx(1.0)
    agree = tl.metrics["agreement_with_final"]
    assert agree[0] == pytest.approx(0.0) and abs(agree[1]) < 0.2
    # 2 bits (four colours) less a permutation baseline of a few hundredths
    assert tl.metrics["signalling"][2:] == pytest.approx([2.0] * 3, abs=0.1)
    assert tl.metrics["message_entropy"][0] == 0.0
    assert tl.formed["signalling"] == 20 and tl.thresholds["signalling"] == pytest.approx(
        0.9 * tl.metrics["signalling"][-1])
    assert math.isnan(tl.metrics["agreement_with_previous"][0])
    assert "protocol formed at epoch 20" in tl.to_text()
    assert tl.to_dict()["formed_epoch"] == 20
    custom = protocol_timeline(records, thresholds={"signalling": 5.0})
    assert custom.formed["signalling"] is None


def test_snapshot_timeline_of_a_parity_run(tmp_path):
    run = tmp_path / "parity"
    cfg = TrainConfig(game="parity", method="dial", epochs=300, eval_every=25, eval_episodes=100)
    train(cfg, run, snapshot_every=50, quiet=True)
    paths = snapshot_paths(run)
    assert [e for e, _ in paths] == [50, 100, 150, 200, 250, 300]
    tl = snapshot_timeline(run, n_episodes=200)
    assert tl.epochs.tolist() == [50, 100, 150, 200, 250, 300]
    assert tl.curve["epoch"].tolist() == list(range(25, 301, 25))
    assert tl.formed_epoch is not None and tl.formed_epoch <= 300
    after = tl.metrics["agreement_with_final"][tl.epochs >= tl.formed_epoch]
    assert (after >= 0.5).all() and tl.stability == pytest.approx(after.min())
    for name in ("message_entropy", "signalling", "listening"):
        assert np.isfinite(tl.metrics[name]).all(), name
    fig = tl.plot()
    assert len(fig.axes) == 3
    with pytest.raises(ProtocolscopeError, match="no snapshots"):
        snapshot_paths(tmp_path)


def test_the_timeline_command_prints_plots_and_writes_json(tmp_path, capsys):
    from protocolscope.cli import main

    run = tmp_path / "parity"
    cfg = TrainConfig(game="parity", method="dial", epochs=200, eval_every=50,
                      eval_episodes=50)
    train(cfg, run, snapshot_every=50, quiet=True)
    png, js = tmp_path / "t.png", tmp_path / "t.json"
    assert main(["timeline", str(run), "--episodes", "100", "--plot", str(png),
                 "--json", str(js)]) == 0
    out = capsys.readouterr().out
    expected = snapshot_timeline(run, n_episodes=100)
    assert out.startswith(expected.to_text())
    assert png.stat().st_size > 0
    data = json.loads(js.read_text())
    assert data["epochs"] == [50, 100, 150, 200]
    matter = data["messages_matter"]
    assert matter["epochs"] == [50, 100, 150, 200] and len(matter["formed"]) == 4
    assert "messages matter (shuffle drop > 0" in out
    since = matter["formed_from"]  # the first epoch from which every later test passes
    assert since is None or all(matter["formed"][matter["epochs"].index(since):])
    assert main(["timeline", str(run), "--json", str(js)]) == 2  # exists: refused
    assert "already exists" in capsys.readouterr().err
    assert main(["timeline", str(tmp_path)]) == 2
    assert "no snapshots" in capsys.readouterr().err
