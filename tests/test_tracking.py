"""--track-metrics: chosen protocol metrics measured at every evaluation into columns of
RUN/metrics.csv, equal to measuring the checkpoint afterwards, without moving training's
numbers, resumed with the curve, and read by plot, the timeline and the report."""

from __future__ import annotations

import math

import pytest

from protocolscope import TrainConfig, load_checkpoint, train
from protocolscope.analysis import protocol_metrics
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.play import sample_episodes
from protocolscope.reports.runs import read_tracked
from protocolscope.runs.rundir import METRICS_FIELDS, read_curve, read_metrics
from protocolscope.training.loop import EVAL_SEED_OFFSET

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
    plain = _wallless(read_metrics(tmp_path / "plain" / "metrics.csv"))
    rows = _wallless(read_metrics(tmp_path / "tracked" / "metrics.csv"))
    assert plain == [{k: v for k, v in r.items() if k in METRICS_FIELDS} for r in rows]
    header = (tmp_path / "tracked" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[:len(METRICS_FIELDS)] == list(METRICS_FIELDS)
    assert "message_entropy" in header[len(METRICS_FIELDS):]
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
    before = read_tracked(run)["message_entropy"]
    row = (run / "metrics.csv").read_text().splitlines()[-1].split(",")
    row[0], row[-2] = "75", "9"  # a row past the checkpoint, as a crash leaves it
    (run / "metrics.csv").open("a").write(",".join(row) + "\n")
    train(_cfg(100), run, resume=True, quiet=True, track_metrics="message_entropy",
          track_episodes=50)
    tracked = read_tracked(run)
    assert tracked["epoch"] == [25.0, 50.0, 75.0, 100.0]
    assert tracked["message_entropy"][:2] == before
    assert all(math.isfinite(v) and v != 9 for v in tracked["message_entropy"])


def test_tracking_starts_on_a_resume_and_earlier_rows_stay_empty(tmp_path):
    run = tmp_path / "run"
    train(_cfg(50), run, quiet=True)
    train(_cfg(100), run, resume=True, quiet=True, track_metrics="message_entropy",
          track_episodes=50)
    curve = read_curve(run)
    assert curve["epoch"].tolist() == [25, 50, 75, 100]
    values = curve["message_entropy"]
    assert math.isnan(values[0]) and math.isnan(values[1]) and math.isfinite(values[3])


def test_plot_timeline_and_report_read_the_tracked_columns(tmp_path):
    from protocolscope.analysis.timeline import protocol_timeline
    from protocolscope.reports.html_report import tracked_section
    from protocolscope.reports.plot import plot_runs

    run = tmp_path / "run"
    train(_cfg(50), run, quiet=True, track_metrics="message_entropy", track_episodes=50)
    plotted = plot_runs([run], metric="message_entropy")
    assert plotted.groups[0].epochs.tolist() == [25, 50]
    with pytest.raises(ProtocolscopeError, match="or a tracked one: message_entropy"):
        plot_runs([run], metric="nope")
    tracked = read_tracked(run)
    record = sample_episodes(load_checkpoint(run / "checkpoint.pt"), n_episodes=50)
    tl = protocol_timeline([(50, record)], tracked=tracked)
    assert tl.tracked_keys() == ["message_entropy"]
    assert f"message_entropy: last {tracked['message_entropy'][-1]:.3f} (epoch 50)" in str(tl)
    section = tracked_section(tracked)
    assert section is not None and "message_entropy" in section.body


def test_unknown_metric_names_are_one_line(tmp_path, capsys):
    with pytest.raises(ProtocolscopeError, match="unknown metric 'entropy'"):
        train(_cfg(25), tmp_path / "r", quiet=True, track_metrics="entropy")
    assert not (tmp_path / "r").exists()
    assert main(["train", "parity", "--epochs", "25", "--out", str(tmp_path / "c"),
                 "--track-metrics", "message_entropy,nope"]) == 2
    assert "choose from message_entropy" in capsys.readouterr().err


def test_metrics_csv_adds_a_tracked_column_once_and_drops_a_torn_line(tmp_path):
    """The oracle is the file written by hand: fixed columns, then the tracked ones."""
    from protocolscope.runs.rundir import append_metrics, write_metrics

    base = {"epoch": 1, "wall_s": 0.5, "train_reward": 0.1, "test_reward": 0.2,
            "test_normalised": 0.3, "loss": 1.0}
    write_metrics(tmp_path, [base])
    append_metrics(tmp_path, {**base, "epoch": 2, "m": 0.25, "m:baseline": math.nan})
    append_metrics(tmp_path, {**base, "epoch": 3, "m": 0.5, "m:baseline": 0.125})
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0] == ",".join([*METRICS_FIELDS, "m", "m:baseline"])
    assert lines[1] == "1,0.5,0.1,0.2,0.3,1,,,,"
    assert lines[2] == "2,0.5,0.1,0.2,0.3,1,,,0.25,"
    assert lines[3] == "3,0.5,0.1,0.2,0.3,1,,,0.5,0.125"
    with open(tmp_path / "metrics.csv", "a") as fh:
        fh.write("4,0.5,0.1,0.2,0.3,1,,,0.5\n")  # torn within the tracked columns
    rows = read_metrics(tmp_path / "metrics.csv")
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert math.isnan(rows[0]["m"]) and rows[2]["m:baseline"] == 0.125
