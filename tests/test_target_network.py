"""The original code's target network (``target_bn="initial"``) and raw pixels
(``pixel_scale=255``), issue 24: each against a hand-computed case."""

import math

import pytest
import torch

from protocolscope import TrainConfig, train
from protocolscope.errors import ProtocolscopeError
from protocolscope.training.learner import Learner
from protocolscope.training.loop import read_metrics


def _cfg(**kw):
    base = dict(game="colour-digit", hidden=16, batch_size=8, eval_every=2, eval_episodes=20,
                valid_episodes=0)
    base.update(kw)
    return TrainConfig(**base)


def _buffers(net):
    return {k: v.clone() for k, v in net.named_buffers() if "running" in k}


def _learner(cfg):
    torch.manual_seed(cfg.seed)
    return Learner(cfg, cfg.make_game())


def test_initial_target_stays_in_eval_mode_on_the_initial_statistics():
    learner = _learner(_cfg(target_bn="initial", pixel_scale=255.0))
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        learner.train_epoch(gen)
    learner.algorithm.sync_target(learner.net)
    learner.train_epoch(gen)
    assert not learner.target.training
    moved = _buffers(learner.net)
    assert any(v.abs().sum() > 0 and not torch.equal(v, torch.ones_like(v))
               for v in moved.values())  # the online network's statistics moved
    for name, value in _buffers(learner.target).items():
        expected = torch.zeros_like(value) if "mean" in name else torch.ones_like(value)
        assert torch.equal(value, expected), name
    # the sync copied every parameter
    for (name, p_t), p in zip(learner.target.named_parameters(), learner.net.parameters(),
                              strict=True):
        assert p_t.shape == p.shape, name


def test_initial_sync_copies_parameters_only_and_batch_sync_copies_everything():
    for target_bn in ("initial", "batch"):
        learner = _learner(_cfg(target_bn=target_bn))
        gen = torch.Generator().manual_seed(1)
        learner.train_epoch(gen)
        learner.algorithm.sync_target(learner.net)
        for p_t, p in zip(learner.target.parameters(), learner.net.parameters(), strict=True):
            assert torch.equal(p_t, p)
        same = [torch.equal(a, b) for a, b in zip(_buffers(learner.target).values(),
                                                  _buffers(learner.net).values(), strict=True)]
        assert all(same) if target_bn == "batch" else not any(same)


def test_initial_target_batch_norm_is_the_fixed_affine_map():
    """gamma * x / sqrt(1 + eps) + beta, by hand, whatever the batch."""
    learner = _learner(_cfg(target_bn="initial"))
    bn = learner.target.task_bn
    with torch.no_grad():
        bn.bn.weight.uniform_(0.5, 2.0)
        bn.bn.bias.uniform_(-1.0, 1.0)
    x = torch.randn(1, 7, 16) * 100 + 30
    got = bn(x)
    gamma, beta = bn.bn.weight.view(1, 1, -1), bn.bn.bias.view(1, 1, -1)
    expected = gamma * x / math.sqrt(1 + bn.bn.eps) + beta
    torch.testing.assert_close(got, expected)


def test_initial_target_ignores_bn_eval_batch():
    learner = _learner(_cfg(target_bn="initial", bn_eval="batch"))
    x = torch.randn(1, 5, 16) + 3
    bn = learner.target.task_bn
    expected = bn.bn.weight * x / math.sqrt(1 + bn.bn.eps) + bn.bn.bias
    torch.testing.assert_close(bn(x), expected)


def test_batch_target_is_the_default_and_trains_as_before():
    assert TrainConfig().target_bn == "batch" and TrainConfig().pixel_scale == 1.0
    learner = _learner(_cfg())
    learner.train_epoch(torch.Generator().manual_seed(0))
    assert learner.target.training


def test_the_target_choice_changes_the_bootstrap():
    losses = {}
    for target_bn in ("batch", "initial"):
        learner = _learner(_cfg(game="multi-step", target_bn=target_bn, pixel_scale=255.0))
        gen = torch.Generator().manual_seed(0)
        losses[target_bn] = [float(learner.train_epoch(gen)[0]) for _ in range(2)]
    assert losses["batch"][0] != losses["initial"][0]


def test_population_members_match_single_runs_with_the_initial_target():
    cfg = _cfg(game="multi-step", target_bn="initial", pixel_scale=255.0, target_update=2)
    singles = []
    for seed in (0, 1):
        learner = _learner(TrainConfig(**{**cfg.to_dict(), "seed": seed}))
        gen = torch.Generator().manual_seed(seed)
        singles.append([])
        for epoch in range(4):
            if epoch and epoch % 2 == 0:
                learner.algorithm.sync_target(learner.net)
            singles[-1].append(float(learner.train_epoch(gen)[0]))
    configs = [TrainConfig(**{**cfg.to_dict(), "seed": s}) for s in (0, 1)]
    pop = Learner(configs, configs[0].make_game())
    gens = [torch.Generator().manual_seed(s) for s in (0, 1)]
    pops = [[], []]
    for epoch in range(4):
        if epoch and epoch % 2 == 0:
            pop.algorithm.sync_target(pop.net)
        losses, _ = pop.train_epoch(gens)
        for k in range(2):
            pops[k].append(float(losses[k]))
    for k in range(2):
        assert pops[k] == pytest.approx(singles[k], rel=1e-5)


def test_resume_with_the_initial_target_is_exact(tmp_path):
    cfg = _cfg(game="multi-step", target_bn="initial", pixel_scale=255.0, epochs=8,
               target_update=3)
    train(cfg, tmp_path / "full", quiet=True)
    train(TrainConfig(**{**cfg.to_dict(), "epochs": 4}), tmp_path / "part", quiet=True)
    train(cfg, tmp_path / "part", resume=True, quiet=True)

    def rows(path):
        return [{k: v for k, v in r.items() if k != "wall_s"}
                for r in read_metrics(path / "metrics.csv")]

    assert rows(tmp_path / "part") == rows(tmp_path / "full")


@pytest.mark.parametrize("game", ["multi-step", "colour-digit"])
def test_pixel_scale_255_gives_the_raw_bytes(game):
    images = {}
    for scale in (1.0, 255.0, 2.0):
        g = TrainConfig(game=game, pixel_scale=scale).make_game()
        batch = g.reset(4, torch.Generator().manual_seed(0))
        images[scale] = g.observe(batch, 0)
    raw = images[255.0]
    assert raw.max() == 255 and torch.equal(raw, raw.round())  # whole bytes
    assert images[1.0].max() <= 1.0
    torch.testing.assert_close(images[1.0] * 255, raw)
    torch.testing.assert_close(images[2.0], images[1.0] * 2)


def test_bad_values_are_one_line_errors():
    with pytest.raises(ProtocolscopeError, match="has no pixels"):
        TrainConfig(game="switch", pixel_scale=255.0)
    with pytest.raises(ProtocolscopeError, match="pixel_scale must be > 0"):
        TrainConfig(game="multi-step", pixel_scale=0.0)
    with pytest.raises(ProtocolscopeError, match="unknown target_bn"):
        TrainConfig(target_bn="frozen")
    with pytest.raises(ProtocolscopeError, match="pixel_scale"):
        TrainConfig(game="multi-step", game_params={"pixel_scale": 255})
