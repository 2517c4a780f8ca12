"""--track-metrics: chosen protocol metrics measured at every evaluation into
RUN/tracked_metrics.csv, equal to measuring the checkpoint afterwards, without moving
training's numbers, and resumed like metrics.csv."""

from __future__ import annotations

import math

import pytest

from protocolscope import TrainConfig, load_checkpoint, train
from protocolscope.analysis import protocol_metrics
from protocolscope.analysis.tracking import read_tracked
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.play import sample_episodes
from protocolscope.rundir import read_metrics
from protocolscope.train import EVAL_SEED_OFFSET

NAMES = "message_entropy,signalling_information"


def _cfg(epochs: int) -> TrainConfig:
    return TrainConfig(game="parity", method="dial", hidden=16, epochs=epochs, eval_every=25,
                       eval_episodes=50)


def _wallless(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def test_tracked_metrics_are_the_checkpoints_and_training_is_untouched(tmp_path):
    train(_cfg(100), tmp_path / "plain", quiet=True)
    train(_cfg(100), tmp_path / "tracked", quiet=True, track_metrics=NAMES,
          track_episodes=100)
    assert _wallless(read_metrics(tmp_path / "plain" / "metrics.csv")) == _wallless(
        read_metrics(tmp_path / "tracked" / "metrics.csv"))
    tracked = read_tracked(tmp_path / "tracked")
    assert tracked["epoch"] == [25.0, 50.0, 75.0, 100.0]
    assert {"message_entropy", "message_entropy:baseline", "signalling_information[bit]",
            "signalling_information[bit]:baseline"} <= set(tracked)
    # the oracle: the final checkpoint, sampled and measured afterwards
    ckpt = load_checkpoint(tmp_path / "tracked" / "checkpoint.pt")
    seed = ckpt.config.seed + EVAL_SEED_OFFSET
    found = protocol_metrics(sample_episodes(ckpt, n_episodes=100, seed=seed), n_shuffles=5,
                             seed=seed, metrics=NAMES.split(","))
    for key, result in found.results.items():
        assert tracked[key][-1] == pytest.approx(result.value, rel=1e-7), key


def test_a_resumed_run_keeps_the_tracked_rows_up_to_its_checkpoint(tmp_path):
    run = tmp_path / "run"
    train(_cfg(50), run, quiet=True, track_metrics="message_entropy", track_episodes=50)
    (run / "tracked_metrics.csv").open("a").write("75,9\n")  # a row past the checkpoint
    train(_cfg(100), run, resume=True, quiet=True, track_metrics="message_entropy",
          track_episodes=50)
    tracked = read_tracked(run)
    assert tracked["epoch"] == [25.0, 50.0, 75.0, 100.0]
    assert all(math.isfinite(v) and v != 9 for v in tracked["message_entropy"])


def test_unknown_metric_names_are_one_line(tmp_path, capsys):
    with pytest.raises(ProtocolscopeError, match="unknown metric 'entropy'"):
        train(_cfg(25), tmp_path / "r", quiet=True, track_metrics="entropy")
    assert not (tmp_path / "r").exists()
    assert main(["train", "parity", "--epochs", "25", "--out", str(tmp_path / "c"),
                 "--track-metrics", "message_entropy,nope"]) == 2
    assert "choose from message_entropy" in capsys.readouterr().err
