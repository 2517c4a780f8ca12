"""Checkpoints: exact round trip, and clear refusals of anything else."""

import json
import pickle
from pathlib import Path

import pytest
import torch

import protocolscope
from protocolscope import TrainConfig, evaluate, load_checkpoint, train
from protocolscope.errors import ProtocolscopeError
from protocolscope.runs.checkpoint import save_checkpoint
from protocolscope.training.loop import EVAL_SEED_OFFSET


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(game="switch", method="dial", hidden=16, epochs=30, eval_every=10,
                      eval_episodes=100)
    train(cfg, out, quiet=True)
    return out


def test_run_writes_its_files(run_dir):
    for name in ("checkpoint.pt", "config.json", "metrics.csv", "run.json"):
        assert (run_dir / name).is_file()
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["version"] == protocolscope.__version__
    assert meta["seed"] == 0 and "git_revision" in meta
    lines = (run_dir / "metrics.csv").read_text().splitlines()
    assert lines[0] == ("epoch,wall_s,train_reward,test_reward,test_normalised,loss,"
                        "valid_reward,valid_normalised")
    assert [int(line.split(",")[0]) for line in lines[1:]] == [10, 20, 30]


def test_snapshots_keep_the_network_of_each_evaluation(tmp_path):
    cfg = TrainConfig(game="parity", hidden=8, epochs=30, eval_every=10, eval_episodes=50)
    result = train(cfg, tmp_path / "run", snapshot_every=20, quiet=True)
    snaps = sorted((tmp_path / "run" / "snapshots").iterdir())
    assert [p.name for p in snaps] == ["epoch0000020.pt"]
    snap = load_checkpoint(snaps[0])
    assert snap.epoch == 20 and snap.config == cfg
    # the snapshot evaluates to what metrics.csv recorded at epoch 20
    recorded = [r for r in result.history if r["epoch"] == 20][0]["test_normalised"]
    assert evaluate(snap, episodes=50, seed=cfg.seed + EVAL_SEED_OFFSET)[
        "normalised_reward"] == pytest.approx(recorded)
    with pytest.raises(ProtocolscopeError, match="snapshot"):
        train(cfg, None, snapshot_every=10, quiet=True)
    with pytest.raises(ProtocolscopeError, match="snapshot_every"):
        train(cfg, tmp_path / "other", snapshot_every=-1, quiet=True)


def test_round_trip_reproduces_evaluation_exactly(run_dir):
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    assert ckpt.epoch == 30 and ckpt.config.hidden == 16
    a = evaluate(ckpt, episodes=300, seed=5)
    b = evaluate(load_checkpoint(run_dir / "checkpoint.pt"), episodes=300, seed=5)
    assert a == b
    # and the same as evaluating the in-memory network that was saved
    cfg = ckpt.config
    result = train(cfg, quiet=True)
    assert evaluate(result.checkpoint, episodes=300, seed=5)["mean_reward"] == a["mean_reward"]


def test_pickled_code_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (Path.touch, (marker,))

    path = tmp_path / "evil.pt"
    with open(path, "wb") as fh:
        pickle.dump({"format": "protocolscope-checkpoint", "x": Evil()}, fh)
    with pytest.raises(ProtocolscopeError, match="refused|not a readable"):
        load_checkpoint(path)
    torch_path = tmp_path / "evil_torch.pt"
    torch.save({"format": "protocolscope-checkpoint", "x": Evil()}, torch_path)
    marker.unlink(missing_ok=True)
    with pytest.raises(ProtocolscopeError, match="refused"):
        load_checkpoint(torch_path)
    assert not marker.exists()


def test_truncated_file(run_dir, tmp_path):
    data = (run_dir / "checkpoint.pt").read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ProtocolscopeError, match=r"truncated\.pt.*(truncated|corrupt)"):
        load_checkpoint(bad)


def test_not_a_checkpoint(tmp_path):
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    with pytest.raises(ProtocolscopeError, match="notes.pt"):
        load_checkpoint(text)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ProtocolscopeError, match="not a protocolscope checkpoint"):
        load_checkpoint(other)
    with pytest.raises(ProtocolscopeError, match="no such"):
        load_checkpoint(tmp_path / "missing.pt")


def test_unsupported_format_version(run_dir, tmp_path):
    data = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    data["format_version"] = 99
    path = tmp_path / "future.pt"
    torch.save(data, path)
    with pytest.raises(ProtocolscopeError, match="format version 99"):
        load_checkpoint(path)


def test_config_that_does_not_match_weights(run_dir, tmp_path):
    data = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    cfg = json.loads(data["config"])
    cfg["hidden"] = 32
    data["config"] = json.dumps(cfg)
    path = tmp_path / "mismatch.pt"
    torch.save(data, path)
    with pytest.raises(ProtocolscopeError, match="weights do not match"):
        load_checkpoint(path)


def test_inference_only_export(run_dir, tmp_path):
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    slim = tmp_path / "slim.pt"
    save_checkpoint(slim, ckpt.config, ckpt.net, ckpt.epoch)
    assert slim.stat().st_size < (run_dir / "checkpoint.pt").stat().st_size
    assert evaluate(load_checkpoint(slim), 200) == evaluate(ckpt, 200)


def test_refuses_to_overwrite_a_run(run_dir):
    cfg = TrainConfig(game="switch", hidden=16, epochs=10, eval_every=10, eval_episodes=10)
    with pytest.raises(ProtocolscopeError, match="already holds a run"):
        train(cfg, run_dir, quiet=True)
