"""``init_from``: a new run starts from another run's network weights."""

from __future__ import annotations

import pytest
import torch

from protocolscope import TrainConfig, load_checkpoint, train, train_population
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.training.learner import Learner

BASE = dict(game="parity", method="dial", hidden=8, batch_size=4, eval_every=2,
            eval_episodes=4, valid_episodes=0)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("source") / "run"
    train(TrainConfig(**BASE, epochs=4, seed=5), out, quiet=True)
    return out / "checkpoint.pt"


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_every_member_starts_from_the_checkpoint_and_its_target_is_a_copy(source):
    weights = load_checkpoint(source).net.state_dict()
    configs = [TrainConfig(**BASE, epochs=1, seed=s, init_from=str(source)) for s in (0, 1)]
    learner = Learner(configs, configs[0].make_game())
    fresh = learner.member_network(0).state_dict()
    assert not _same(fresh, weights)  # seed 0's own draw differs
    learner.start_from(source)
    for k in (0, 1):
        assert _same(learner.member_network(k).state_dict(), weights)
    online = [p.detach().clone() for p in learner.net.parameters()]
    target = [p.detach() for p in learner.target.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(online, target, strict=True))


def test_a_run_trained_from_a_checkpoint_records_it_and_resumes(tmp_path, source):
    cfg = TrainConfig(**BASE, epochs=2, seed=0, init_from=str(source))
    train(cfg, tmp_path / "run", quiet=True)
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt.config.init_from == str(source)
    # resuming takes the run's own weights, not the source's again
    before = ckpt.net.state_dict()
    train(TrainConfig(**{**BASE, "epochs": 4, "seed": 0, "init_from": str(source)}),
          tmp_path / "run", resume=True, quiet=True)
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt").epoch == 4
    assert not _same(before, load_checkpoint(source).net.state_dict())


def test_a_checkpoint_of_another_shape_is_a_one_line_error_before_the_run_exists(
        tmp_path, source, capsys):
    out = tmp_path / "run"
    code = main(["train", "parity", "--method", "dial", "--hidden", "16", "--epochs", "1",
                 "--init-from", str(source), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1
    assert "its weights do not fit this run's network" in err and str(source) in err
    with pytest.raises(ProtocolscopeError, match="no such checkpoint file"):
        Learner(TrainConfig(**BASE, epochs=1), TrainConfig(**BASE).make_game()).start_from(
            tmp_path / "missing.pt")
    code = main(["train", "parity", "--epochs", "1", "--init-from", str(tmp_path / "nope.pt"),
                 "--out", str(out), "--quiet"])
    assert code != 0 and "no such checkpoint file" in capsys.readouterr().err
    assert not out.exists()


def test_a_population_directory_starts_each_run_from_its_own_seeds_member(
        tmp_path, capsys):
    source = tmp_path / "first"
    train_population(TrainConfig(**BASE, epochs=2), [3, 4], source, quiet=True)
    members = {s: load_checkpoint(source / f"seed-{s}" / "checkpoint.pt").net.state_dict()
               for s in (3, 4)}
    assert not _same(members[3], members[4])
    configs = [TrainConfig(**BASE, epochs=1, seed=s, init_from=str(source)) for s in (4, 3)]
    learner = Learner(configs, configs[0].make_game())
    learner.start_from(source)
    for k, seed in enumerate((4, 3)):
        assert _same(learner.member_network(k).state_dict(), members[seed])
    # a seed the directory lacks: one line, before the run directory is made
    out = tmp_path / "second"
    code = main(["train", "parity", "--method", "dial", "--hidden", "8", "--epochs", "1",
                 "--seeds", "3-5", "--init-from", str(source), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1
    assert "seed-5/checkpoint.pt" in err and not out.exists()
