"""Crash and resume: a run killed with SIGKILL and resumed matches an uninterrupted one."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocolscope import TrainConfig, load_checkpoint, train
from protocolscope.errors import ProtocolscopeError
from protocolscope.runs.storage import cpu_kind
from protocolscope.training.loop import read_metrics

ARGS = ["parity", "--method", "dial", "--hidden", "16", "--epochs", "600", "--eval-every", "50",
        "--eval-episodes", "100", "--seed", "3"]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "protocolscope.cli", *args]


def _without_wall(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL")
def test_sigkill_then_resume_matches_uninterrupted(tmp_path):
    ref, crashed = tmp_path / "ref", tmp_path / "crashed"
    subprocess.run(_cli("train", *ARGS, "--out", str(ref), "--quiet"), check=True)
    proc = subprocess.Popen(_cli("train", *ARGS, "--out", str(crashed), "--quiet",
                                 "--checkpoint-every", "100"))
    deadline = time.time() + 60
    while not (crashed / "checkpoint.pt").exists() and time.time() < deadline:
        time.sleep(0.02)
    time.sleep(random.uniform(0.0, 0.5))  # kill at a random moment after the first checkpoint
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    ckpt = load_checkpoint(crashed / "checkpoint.pt")  # the last complete checkpoint loads
    assert 100 <= ckpt.epoch <= 600
    lines = (crashed / "metrics.csv").read_text().splitlines()
    assert all(line.count(",") == 7 for line in lines)  # no torn line
    subprocess.run(_cli("train", *ARGS, "--out", str(crashed), "--quiet", "--resume"),
                   check=True)
    assert _without_wall(read_metrics(crashed / "metrics.csv")) == _without_wall(
        read_metrics(ref / "metrics.csv"))


def test_resume_with_more_epochs_matches_a_longer_run(tmp_path):
    cfg = TrainConfig(game="switch", hidden=16, epochs=60, eval_every=10, eval_episodes=50)
    full = train(cfg, tmp_path / "full", quiet=True)
    short = TrainConfig(**{**cfg.to_dict(), "epochs": 30})
    train(short, tmp_path / "part", quiet=True)
    resumed = train(cfg, tmp_path / "part", resume=True, quiet=True)
    assert len(resumed.history) == len(full.history) == 6
    assert _without_wall(read_metrics(tmp_path / "part" / "metrics.csv")) == _without_wall(
        read_metrics(tmp_path / "full" / "metrics.csv"))
    other = TrainConfig(**{**cfg.to_dict(), "lr": 1e-3})
    with pytest.raises(ProtocolscopeError,
                       match=r"different config .*\(lr: saved 0.0005, now "
                             r"0.001; only --epochs and --compile may change\)"):
        train(other, tmp_path / "part", resume=True, quiet=True)
    # run.json keeps both sittings: what produced epochs 0-30 and what produced 30-60
    meta = json.loads((tmp_path / "part" / "run.json").read_text())
    assert [seg["resumed_from_epoch"] for seg in meta["segments"]] == [None, 30]
    assert meta["resumed_from_epoch"] == 30 and meta["seed"] == cfg.seed
    assert all(seg["git_revision"] == meta["git_revision"] for seg in meta["segments"])
    assert all(seg["cpu"] == cpu_kind() for seg in meta["segments"])
    assert json.loads((tmp_path / "full" / "run.json").read_text())["segments"][0][
        "resumed_from_epoch"] is None


def test_resume_needs_a_checkpoint(tmp_path):
    cfg = TrainConfig(game="parity", hidden=8, epochs=10, eval_every=10, eval_episodes=10)
    with pytest.raises(ProtocolscopeError, match="nothing to resume"):
        train(cfg, tmp_path / "empty", resume=True, quiet=True)


def test_same_seed_same_metrics(tmp_path):
    cfg = TrainConfig(game="switch", hidden=16, epochs=40, eval_every=10, eval_episodes=100)
    a = train(cfg, tmp_path / "a", quiet=True)
    b = train(cfg, tmp_path / "b", quiet=True)
    assert _without_wall(a.history) == _without_wall(b.history)
    c = train(TrainConfig(**{**cfg.to_dict(), "seed": 1}), tmp_path / "c", quiet=True)
    assert _without_wall(c.history) != _without_wall(a.history)


def test_overwrite_replaces_a_run(tmp_path):
    cfg = TrainConfig(game="parity", hidden=8, epochs=10, eval_every=10, eval_episodes=10)
    train(cfg, tmp_path / "r", quiet=True)
    train(cfg, tmp_path / "r", overwrite=True, quiet=True)
    assert len(read_metrics(Path(tmp_path / "r" / "metrics.csv"))) == 1


def test_a_game_option_given_as_its_default_is_the_same_run(tmp_path):
    """``--game-param n_objects=4`` builds the game that no flag builds: resumable."""
    tiny = dict(game="lewis", hidden=8, eval_every=10, eval_episodes=10)
    train(TrainConfig(**tiny, epochs=10, game_params={"n_objects": 4}), tmp_path / "r",
          quiet=True)
    assert train(TrainConfig(**tiny, epochs=20), tmp_path / "r", resume=True,
                 quiet=True).history[-1]["epoch"] == 20
    with pytest.raises(ProtocolscopeError, match="game_params: saved {}, now {'n_objects': 8}"):
        train(TrainConfig(**tiny, epochs=30, game_params={"n_objects": 8}), tmp_path / "r",
              resume=True, quiet=True)
