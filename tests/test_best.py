"""best.pt: the checkpoint of the best validation evaluation, reported on test."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from protocolscope import TrainConfig, evaluate, load_checkpoint, train
from protocolscope.cli import main
from protocolscope.runs.checkpoint import read_checkpoint_file
from protocolscope.runs.rundir import REQUIRED_METRICS, read_metrics
from protocolscope.training.loop import EVAL_SEED_OFFSET, VALID_SEED_OFFSET, train_population

CFG = TrainConfig(game="switch", hidden=32, epochs=300, eval_every=25, eval_episodes=100)


def _model(path):
    return read_checkpoint_file(path)["model"]


def _same_weights(a, b, **tol):
    return a.keys() == b.keys() and all(torch.allclose(a[k], b[k], **tol) for k in a)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("best") / "run"
    return out, train(CFG, out, quiet=True)


def test_best_is_the_first_argmax_of_the_validation_column(run):
    out, result = run
    rows = read_metrics(out / "metrics.csv")
    valid = np.array([r["valid_normalised"] for r in rows])
    assert len(set(valid)) > 2  # the column moves: the choice is not trivial
    assert any(r["valid_normalised"] != r["test_normalised"] for r in rows)  # its own episodes
    chosen = rows[int(np.argmax(valid))]  # np.argmax: the first of equals
    best = load_checkpoint(out / "best.pt")
    assert best.epoch == chosen["epoch"] == result.extra["best"]["epoch"]
    assert best.meta["best"]["valid_normalised"] == pytest.approx(chosen["valid_normalised"])
    assert "optimizer" not in best.raw  # inference-only, as a snapshot
    # evaluated again: the validation score it was chosen by, and the test score reported
    again = evaluate(best, episodes=CFG.eval_episodes, seed=CFG.seed + VALID_SEED_OFFSET,
                     split="train")
    assert again["normalised_reward"] == pytest.approx(chosen["valid_normalised"])
    test = evaluate(best, episodes=CFG.eval_episodes, seed=CFG.seed + EVAL_SEED_OFFSET)
    assert test["normalised_reward"] == pytest.approx(chosen["test_normalised"])
    # checkpoint.pt records the same choice (what a resume starts from)
    assert read_checkpoint_file(out / "checkpoint.pt")["best"] == best.raw["best"]


def test_best_pt_loads_in_the_cli(run, capsys):
    out, _ = run
    assert main(["evaluate", str(out / "best.pt"), "--episodes", "20"]) == 0
    assert json.loads(capsys.readouterr().out)["epoch"] == load_checkpoint(out / "best.pt").epoch


def test_validation_changes_nothing_that_training_draws(run, tmp_path):
    out, _ = run
    off = train(dataclasses.replace(CFG, valid_episodes=0), tmp_path / "off", quiet=True)
    assert not (tmp_path / "off" / "best.pt").exists() and "best" not in off.extra
    with_valid = read_metrics(out / "metrics.csv")
    without = read_metrics(tmp_path / "off" / "metrics.csv")
    keep = [k for k in REQUIRED_METRICS if k != "wall_s"]
    assert [{k: r[k] for k in keep} for r in without] == [{k: r[k] for k in keep}
                                                          for r in with_valid]
    assert all("valid_normalised" not in r for r in without)


def test_resume_keeps_the_best_so_far(run, tmp_path):
    out, _ = run
    part = tmp_path / "part"
    train(dataclasses.replace(CFG, epochs=150), part, quiet=True)
    train(CFG, part, resume=True, quiet=True)
    assert read_checkpoint_file(part / "best.pt")["best"] == read_checkpoint_file(
        out / "best.pt")["best"]
    assert _same_weights(_model(part / "best.pt"), _model(out / "best.pt"), rtol=0, atol=0)


def test_a_population_members_best_is_the_single_runs(tmp_path):
    cfg = TrainConfig(game="parity", hidden=16, epochs=200, eval_every=25, eval_episodes=100)
    train_population(cfg, [0, 1], tmp_path / "pop", quiet=True)
    train(dataclasses.replace(cfg, seed=1), tmp_path / "one", quiet=True)
    member = read_checkpoint_file(tmp_path / "pop" / "seed-1" / "best.pt")
    single = read_checkpoint_file(tmp_path / "one" / "best.pt")
    assert member["epoch"] == single["epoch"]
    assert member["best"]["valid_normalised"] == pytest.approx(
        single["best"]["valid_normalised"], abs=1e-6)
    assert _same_weights(member["model"], single["model"], rtol=1e-4, atol=1e-5)


def test_a_run_directory_from_before_validation_loads_and_resumes(tmp_path):
    from protocolscope.reports.plot import plot_runs

    cfg = TrainConfig(game="parity", hidden=8, epochs=40, eval_every=10, eval_episodes=20)
    out = tmp_path / "old"
    train(dataclasses.replace(cfg, epochs=20), out, quiet=True)
    # as the trainer wrote it before validation: six columns, no best.pt
    lines = (out / "metrics.csv").read_text().splitlines()
    (out / "metrics.csv").write_text("".join(",".join(line.split(",")[:6]) + "\n"
                                             for line in lines))
    (out / "best.pt").unlink()
    data = read_checkpoint_file(out / "checkpoint.pt")
    del data["best"]
    torch.save(data, out / "checkpoint.pt")
    rows = read_metrics(out / "metrics.csv")
    assert [r["epoch"] for r in rows] == [10, 20] and all(set(r) == set(REQUIRED_METRICS)
                                                          for r in rows)
    assert plot_runs([out]).groups[0].epochs.tolist() == [10, 20]
    with pytest.raises(Exception, match="none of the runs has a valid_normalised value"):
        plot_runs([out], metric="valid_normalised")
    train(cfg, out, resume=True, quiet=True)
    rows = read_metrics(out / "metrics.csv")
    assert ["valid_normalised" in r for r in rows] == [False, False, True, True]
    assert load_checkpoint(out / "best.pt").epoch in (30, 40)
