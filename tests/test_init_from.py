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


# ------------------------------------------------------------------ init_grow

SWITCH = dict(game="switch", method="dial", hidden=8, batch_size=4, eval_every=2,
              eval_episodes=4, valid_episodes=0)


@pytest.fixture(scope="module")
def switch3(tmp_path_factory):
    out = tmp_path_factory.mktemp("switch3") / "run"
    train(TrainConfig(**SWITCH, n_agents=3, epochs=4, seed=5), out, quiet=True)
    return out / "checkpoint.pt"


def test_a_grown_network_keeps_every_weight_and_draws_only_the_new_agents_row(switch3):
    old = load_checkpoint(switch3).net
    configs = [TrainConfig(**SWITCH, n_agents=4, epochs=1, seed=s, init_from=str(switch3),
                           init_grow=True) for s in (0, 1)]
    learner = Learner(configs, configs[0].make_game())
    fresh = [learner.member_network(k).state_dict() for k in (0, 1)]
    learner.start_from(switch3)
    was, offsets = old.state_dict(), old.lookup_offsets
    for k in (0, 1):
        net = learner.member_network(k)
        now = net.state_dict()
        agent, new_agent = net.lookup_offsets["agent"], net.lookup_offsets["agent"] + 3
        for name, rows in (("obs", 2), ("action", 3), ("agent", 3)):
            start = net.lookup_offsets[name]
            assert torch.equal(now["lookup"][start:start + rows],
                               was["lookup"][offsets[name]:offsets[name] + rows]), name
        assert torch.equal(now["lookup"][new_agent], fresh[k]["lookup"][new_agent])
        assert agent + 4 == net.vocab
        for stat in ("msg_bn.running_mean", "msg_bn.running_var"):  # 6 days into 10
            assert now[stat].shape[0] == 10 and torch.equal(now[stat][:6], was[stat])
            assert torch.equal(now[stat][6:], was[stat][-1:].expand(4, -1))
        for key in now.keys() - {"lookup", "msg_bn.running_mean", "msg_bn.running_var"}:
            assert torch.equal(now[key], was[key]), key
    assert not torch.equal(fresh[0]["lookup"][agent + 3], fresh[1]["lookup"][agent + 3])


def test_growing_into_the_same_shape_is_init_from(switch3):
    def start(grow):
        cfg = TrainConfig(**SWITCH, n_agents=3, epochs=1, seed=0, init_from=str(switch3),
                          init_grow=grow)
        learner = Learner([cfg], cfg.make_game())
        learner.start_from(switch3)
        return learner.member_network(0).state_dict()

    assert _same(start(True), start(False))


@pytest.mark.parametrize("flags, message", [
    (["--agents", "2"], "the checkpoint has 3 agents, more than this run's 2"),
    (["--agents", "4", "--method", "rial"], "it grows agents and days only"),
    (["--agents", "4", "--hidden", "16"], "it grows agents and days only"),
    (["--agents", "4", "--no-sharing"], "shared networks only"),
])
def test_what_init_grow_cannot_grow_is_one_line_before_the_run_exists(
        tmp_path, switch3, capsys, flags, message):
    out = tmp_path / "run"
    code = main(["train", "switch", "--method", "dial", "--hidden", "8", *flags, "--epochs",
                 "1", "--init-from", str(switch3), "--init-grow", "--out", str(out),
                 "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1 and message in err, err
    assert not out.exists()


def test_init_grow_without_init_from_is_refused():
    with pytest.raises(ProtocolscopeError, match="init_grow needs init_from"):
        TrainConfig(**SWITCH, init_grow=True)
