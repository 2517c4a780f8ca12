"""Training callbacks (protocolscope.training.callbacks; docs/learners.md, "Callbacks")."""

from __future__ import annotations

import json

import protocolscope as ps
from protocolscope.runs.rundir import read_metrics
from protocolscope.training.callbacks import Callback

SMALL = dict(game="switch", batch_size=8, hidden=16, eval_every=10, eval_episodes=32,
             valid_episodes=32)


class Log(Callback):
    def __init__(self):
        self.events = []

    def on_train_start(self, run):
        self.events.append(("start", run.epoch))

    def on_epoch_end(self, run, epoch):
        self.events.append(("epoch", epoch))

    def on_evaluation(self, run, rows):
        self.events.append(("evaluation", rows[0]["epoch"]))
        rows[0]["mine"] = 1.5  # a callback may add a column

    def on_checkpoint(self, run, epoch):
        self.events.append(("checkpoint", epoch))

    def on_train_end(self, run):
        self.events.append(("end", run.done))


class StopWhenSolved(Callback):
    """docs/learners.md's example."""

    def __init__(self, level=0.95):
        self.level = level

    def on_evaluation(self, run, rows):
        if all(r is not None and r["test_normalised"] >= self.level for r in rows):
            run.stop_training = True


def test_the_hooks_run_in_order_and_a_callback_adds_a_column(tmp_path):
    log = Log()
    ps.train(ps.TrainConfig(epochs=20, **SMALL), tmp_path / "run", callbacks=[log],
             checkpoint_every=20)
    epochs = [("epoch", e) for e in range(1, 21)]
    assert log.events == [("start", 0), *epochs[:10], ("evaluation", 10), *epochs[10:],
                          ("evaluation", 20), ("checkpoint", 20), ("end", 20)]
    rows = read_metrics(tmp_path / "run" / "metrics.csv")
    assert [r["mine"] for r in rows] == [1.5, 1.5]  # written after the callback ran


def test_stop_training_ends_the_run_with_a_checkpoint_and_resume_continues(tmp_path):
    class StopAt(Callback):
        def on_evaluation(self, run, rows):
            run.stop_training = rows[0]["epoch"] == 20

    cfg = ps.TrainConfig(epochs=40, **SMALL)
    stopped = ps.train(cfg, tmp_path / "run", callbacks=[StopAt()], checkpoint_every=1000)
    assert stopped.checkpoint.epoch == 20 and [r["epoch"] for r in stopped.history] == [10, 20]
    assert ps.load_checkpoint(tmp_path / "run" / "checkpoint.pt").epoch == 20
    ps.train(cfg, tmp_path / "run", resume=True)
    ps.train(cfg, tmp_path / "whole")

    def curve(run):
        return [{k: v for k, v in row.items() if k != "wall_s"}
                for row in read_metrics(tmp_path / run / "metrics.csv")]

    assert curve("run") == curve("whole")  # stopping early loses nothing


def test_the_documented_early_stop_stops_a_population_once_every_run_is_there(tmp_path):
    cfg = ps.TrainConfig(game="lewis", epochs=600, batch_size=32, hidden=32, eval_every=20,
                         eval_episodes=64, valid_episodes=0, lr=2e-3)
    results = ps.train_population(cfg, [0, 1], tmp_path / "pop",
                                  callbacks=[StopWhenSolved(level=0.45)])
    last = [r.history[-1] for r in results]
    assert all(row["test_normalised"] >= 0.45 for row in last)
    before = [r.history[-2]["test_normalised"] for r in results]
    assert min(before) < 0.45  # it stopped at the first evaluation where all were there
    assert results[0].checkpoint.epoch == last[0]["epoch"] < 600
    saved = json.loads((tmp_path / "pop" / "seed-1" / "config.json").read_text())
    assert saved["seed"] == 1


def test_a_callback_sees_each_checkpoint_after_every_member_is_written(tmp_path):
    seen = []

    class Check(Callback):
        def on_checkpoint(self, run, epoch):
            seen.append([ps.load_checkpoint(out / "checkpoint.pt").epoch for out in run.outs])

    ps.train_population(ps.TrainConfig(epochs=20, **SMALL), [0, 1], tmp_path / "pop",
                        callbacks=[Check()], checkpoint_every=10)
    assert seen == [[10, 10], [20, 20]]
