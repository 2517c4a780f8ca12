"""Population training: members are the single runs of their seeds, and independent."""

import dataclasses

import pytest
import torch

from protocolscope.config import TrainConfig
from protocolscope.model.network import build_network
from protocolscope.model.population import (
    clip_per_member,
    member_network,
    stack_networks,
)
from protocolscope.training.learner import Learner

SEEDS = (0, 3, 5)


def _config(**kw):
    base = dict(game="switch", hidden=16, batch_size=8, eval_episodes=64)
    base.update(kw)
    return TrainConfig(**base)


def _single_losses(cfg, epochs):
    torch.manual_seed(cfg.seed)
    learner = Learner(cfg, cfg.make_game())
    gen = torch.Generator().manual_seed(cfg.seed)
    return [float(learner.train_epoch(gen)[0]) for _ in range(epochs)]


@pytest.mark.parametrize("game,method,share,optimizer", [
    ("switch", "dial", True, "rmsprop"), ("switch", "rial", False, "rmsprop"),
    ("switch", "nocomm", True, "rmsprop"), ("multi-step", "dial", False, "rmsprop"),
    ("colour-digit", "rial", True, "rmsprop"), ("switch", "dial", True, "adam"),
])
def test_members_match_single_runs(game, method, share, optimizer):
    """Member k plays the episodes of ``--seed k``: the same losses, epoch after epoch
    (three updates, so the optimiser, the clipping and the target path agree too)."""
    base = _config(game=game, method=method, share_parameters=share, optimizer=optimizer)
    configs = [dataclasses.replace(base, seed=s) for s in SEEDS]
    pop = Learner(configs, base.make_game())
    gens = [torch.Generator().manual_seed(s) for s in SEEDS]
    pop_losses = torch.stack([pop.train_epoch(gens)[0] for _ in range(3)])  # (3, S)
    for k, cfg in enumerate(configs):
        single = torch.tensor(_single_losses(cfg, 3))
        torch.testing.assert_close(pop_losses[:, k], single, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("share", [True, False])
def test_stack_and_member_round_trip(share):
    cfg = _config(share_parameters=share)
    game = cfg.make_game()
    nets = []
    for s in SEEDS:
        torch.manual_seed(s)
        nets.append(build_network(dataclasses.replace(cfg, seed=s), game))
    pop = stack_networks(nets)
    assert pop.spec.population == len(SEEDS)
    assert pop.gru1.w_hh.shape[0] == len(SEEDS) * (1 if share else game.n_agents)
    for k, net in enumerate(nets):
        back = member_network(pop, k)
        for (name, a), b in zip(net.state_dict().items(), back.state_dict().values(),
                                strict=True):
            assert torch.equal(a, b), name


def test_members_are_independent():
    """Changing member 1's weights changes nothing in member 0's or 2's outputs."""
    cfg = _config(share_parameters=False)
    game = cfg.make_game()
    pop = Learner([dataclasses.replace(cfg, seed=s) for s in SEEDS], game).net.eval()
    b, n = 4, game.n_agents
    obs = torch.randint(0, game.obs_size, (3 * b, n))
    incoming = torch.rand(3 * b, n, 1)
    prev = torch.randint(0, game.n_actions + 1, (3 * b, n))
    before, _, _ = pop(obs, incoming, prev, None, step=1)
    with torch.no_grad():
        for p in pop.parameters():  # member 1's block of every group-major tensor
            p.view(3, -1)[1].add_(1.0)
    after, _, _ = pop(obs, incoming, prev, None, step=1)
    assert torch.equal(before[:b], after[:b]) and torch.equal(before[2 * b:], after[2 * b:])
    assert not torch.allclose(before[b:2 * b], after[b:2 * b])


def test_clipping_is_per_member():
    """clip_per_member == clip_grad_norm_ on each member alone; a big gradient in one
    member does not shrink the others'."""
    params = [torch.nn.Parameter(torch.zeros(3, 4)), torch.nn.Parameter(torch.zeros(3 * 5, 2))]
    grads = [torch.randn(3, 4), torch.randn(15, 2)]
    grads[0][1] *= 100  # member 1 has a large gradient
    for p, g in zip(params, grads, strict=True):
        p.grad = g.clone()
    clip_per_member(params, 3, max_norm=1.0)
    for k in range(3):
        alone = [torch.nn.Parameter(torch.zeros(4)), torch.nn.Parameter(torch.zeros(5, 2))]
        alone[0].grad, alone[1].grad = grads[0][k].clone(), grads[1][5 * k:5 * k + 5].clone()
        torch.nn.utils.clip_grad_norm_(alone, 1.0)
        torch.testing.assert_close(params[0].grad[k], alone[0].grad)
        torch.testing.assert_close(params[1].grad[5 * k:5 * k + 5], alone[1].grad)


def test_a_diverged_member_leaves_the_others_alone():
    cfg = _config()
    configs = [dataclasses.replace(cfg, seed=s) for s in SEEDS]
    pop = Learner(configs, cfg.make_game())
    gens = [torch.Generator().manual_seed(s) for s in SEEDS]
    with torch.no_grad():
        pop.net.out_fc2.weight[1].fill_(float("nan"))  # member 1 (shared: one group each)
    pop.active[1] = False
    losses = torch.stack([pop.train_epoch(gens)[0] for _ in range(2)])
    assert not torch.isfinite(losses[:, 1]).any()
    for k in (0, 2):
        torch.testing.assert_close(losses[:, k], torch.tensor(_single_losses(configs[k], 2)),
                                   rtol=1e-5, atol=1e-7)


def test_population_members_must_share_the_config():
    from protocolscope.errors import ProtocolscopeError

    with pytest.raises(ProtocolscopeError, match="differ only in their seed"):
        Learner([_config(seed=0), _config(seed=1, lr=1e-3)], _config().make_game())


# ----------------------------------------------------------------- the training loop


def _rows(path):
    from protocolscope.training.loop import read_metrics

    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_metrics(path)]


def test_train_population_writes_one_run_directory_per_member(tmp_path):
    import json

    from protocolscope.training.loop import member_dir, train, train_population

    cfg = _config(epochs=200, eval_every=50)
    results = train_population(cfg, [0, 3], tmp_path / "pop", quiet=True)
    assert [r.config.seed for r in results] == [0, 3]
    train(dataclasses.replace(cfg, seed=3), tmp_path / "single", quiet=True)
    out = member_dir(tmp_path / "pop", 3)
    assert json.loads((out / "config.json").read_text())["seed"] == 3
    run = json.loads((out / "run.json").read_text())
    assert run["seed"] == 3 and run["population"] == {"seeds": [0, 3], "members": 2}
    pop_rows, single_rows = _rows(out / "metrics.csv"), _rows(tmp_path / "single/metrics.csv")
    assert [r["epoch"] for r in pop_rows] == [50, 100, 150, 200]
    for a, b in zip(pop_rows, single_rows, strict=True):  # the same run, up to rounding
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-3)
        assert a["test_normalised"] == pytest.approx(b["test_normalised"], abs=0.02)
    # each member directory is a run of its own: evaluate and resume work on it
    from protocolscope import evaluate, load_checkpoint

    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt.config.seed == 3 and ckpt.net.spec.population == 1
    assert evaluate(ckpt, episodes=64)["normalised_reward"] == pytest.approx(
        results[1].history[-1]["test_normalised"], abs=0.2)


def test_population_resume_is_exact(tmp_path):
    from protocolscope.training.loop import member_dir, train_population

    cfg = _config(epochs=150, eval_every=50)
    train_population(cfg, [1, 2], tmp_path / "whole", quiet=True)
    train_population(dataclasses.replace(cfg, epochs=100), [1, 2], tmp_path / "split",
                     quiet=True)
    train_population(cfg, [1, 2], tmp_path / "split", quiet=True, resume=True)
    for seed in (1, 2):
        assert (_rows(member_dir(tmp_path / "split", seed) / "metrics.csv")
                == _rows(member_dir(tmp_path / "whole", seed) / "metrics.csv"))


def test_population_with_a_diverging_member_goes_on(tmp_path, monkeypatch, capsys):
    from protocolscope.training.loop import member_dir, train_population

    real = Learner.train_epoch
    calls = [0]

    def poisoned(self, generators, epoch=None):
        losses, rewards = real(self, generators, epoch)
        calls[0] += 1
        if calls[0] > 60:  # member 1 diverges in the second evaluation window
            losses = losses.clone()
            losses[1] = float("nan")
        return losses, rewards

    monkeypatch.setattr(Learner, "train_epoch", poisoned)
    results = train_population(_config(epochs=150, eval_every=50), [0, 1, 2], tmp_path / "p",
                               quiet=True)
    assert "diverged" in results[1].extra and "diverged" not in results[0].extra
    assert "seed 1" in capsys.readouterr().err
    assert [r["epoch"] for r in _rows(member_dir(tmp_path / "p", 1) / "metrics.csv")] == [50]
    for seed in (0, 2):
        rows = _rows(member_dir(tmp_path / "p", seed) / "metrics.csv")
        assert [r["epoch"] for r in rows] == [50, 100, 150]


# ----------------------------------------------------------------- sweeps


def test_group_populations_groups_by_config_less_seed_and_keeps_workers_busy():
    from protocolscope.sweep import group_populations

    def task(method, seed):
        return {"name": f"{method}{seed}", "config": {"method": method, "seed": seed}}

    tasks = [task(m, s) for m in ("dial", "rial") for s in range(4)]
    grouped = group_populations(tasks, workers=2)
    assert [[t["name"] for t in g["members"]] for g in grouped] == [
        ["dial0", "dial1", "dial2", "dial3"], ["rial0", "rial1", "rial2", "rial3"]]
    # one configuration and two workers: two populations of two, not one of four
    halves = group_populations(tasks[:4], workers=2)
    assert [len(g["members"]) for g in halves] == [2, 2]
    # a lone run stays a single-run task
    assert group_populations(tasks[:1], workers=1) == tasks[:1]


def test_sweep_populations_give_the_runs_of_a_sweep_without(tmp_path):
    from protocolscope.sweep import parse_spec, run_sweep

    spec = parse_spec({"base": {"game": "parity", "epochs": 100, "eval_every": 50,
                                "hidden": 16, "eval_episodes": 100},
                       "grid": {"seed": [0, 1, 2]}})
    grouped = run_sweep(spec, tmp_path / "pop", workers=1, quiet=True)
    single = run_sweep(spec, tmp_path / "one", workers=1, quiet=True, population=False)
    assert grouped.count("done") == single.count("done") == 3
    for run in spec.runs:
        a, b = (_rows(tmp_path / d / run.name / "metrics.csv") for d in ("pop", "one"))
        assert [r["test_normalised"] for r in a] == [r["test_normalised"] for r in b]
        assert [r["loss"] for r in a] == pytest.approx([r["loss"] for r in b], rel=1e-4)
    # a second sweep finds every run finished
    again = run_sweep(spec, tmp_path / "pop", workers=1, quiet=True)
    assert again.count("skipped") == 3
