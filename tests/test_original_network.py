"""The original code's remaining differences (issue 24) as options: batch norm scale
init, per-agent statistics, the full receiver layout, GRU.lua's cell, RIAL's one-hot
receiver, the receiver without a logistic, Colour-Digit's first-step actions, the
continuous test channel and the presets; each against a hand-computed case."""

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from protocolscope import TrainConfig, load_checkpoint
from protocolscope.cli import main
from protocolscope.config import CHOICES, FIELD_HELP, GAME_FIELDS, PRESETS, config_fields
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.evaluate import evaluate
from protocolscope.model.cnet import GroupBatchNorm, GroupGRUCell, StepBatchNorm
from protocolscope.model.dru import DRU
from protocolscope.model.network import build_network
from protocolscope.training.learner import Learner
from protocolscope.training.loop import train

NEW = {"bn_gamma_init": "uniform", "bn_stats": "per-agent", "receiver_layout": "full",
       "gru": "torch7", "rial_receiver": "one-hot", "message_logistic": False,
       "first_actions": "all", "test_channel": "continuous"}
EPS = 1e-5


def _net(game="colour-digit", method="dial", seed=0, **kw):
    cfg = TrainConfig(game=game, method=method, hidden=8, **kw)
    torch.manual_seed(seed)
    return build_network(cfg, cfg.make_game()).double()


# --------------------------------------------------------------- fields and defaults


def test_every_new_field_has_help_choices_and_todays_default():
    default = TrainConfig()
    for name, value in NEW.items():
        assert name in FIELD_HELP
        assert name == "message_logistic" or value in CHOICES[name]
        assert getattr(default, name) != value
    # a config.json written before the fields existed loads with today's behaviour
    old = {k: v for k, v in default.to_dict().items() if k not in NEW}
    assert TrainConfig.from_dict(old) == default


def test_every_preset_field_exists_and_the_presets_differ_where_documented():
    fields = {f.name for f in config_fields()}
    for preset in PRESETS.values():
        assert set(preset) <= fields
    original, first = PRESETS["original"], PRESETS["first-release"]
    assert original["optimizer"] == "rmsprop" and first["optimizer"] == "graves"
    assert {k for k in first if first[k] != original.get(k, getattr(TrainConfig(), k))} == {
        "optimizer", "message_logistic", "test_channel"}
    for key, value in original.items():  # every original setting is on, on Colour-Digit
        assert getattr(TrainConfig.from_preset("original", game="colour-digit"), key) == value
    assert set(GAME_FIELDS) <= set(original)


def test_game_dependent_fields_are_refused_where_the_game_lacks_them():
    with pytest.raises(ProtocolscopeError, match="two-agent game"):
        TrainConfig(game="switch", receiver_layout="full")
    with pytest.raises(ProtocolscopeError, match="no first_actions"):
        TrainConfig(game="multi-step", first_actions="all")
    with pytest.raises(ProtocolscopeError, match="unknown gru"):
        TrainConfig(gru="lstm")


# ----------------------------------------------------------------- batch norm scale


def test_uniform_gamma_is_torch7s_reset_drawn_after_every_other_weight():
    one, uniform = _net(), _net(bn_gamma_init="uniform")
    torch.manual_seed(0)  # by hand: the default network, then U(0, 1) per batch norm
    _ = build_network(TrainConfig(game="colour-digit", hidden=8),
                      TrainConfig(game="colour-digit").make_game())
    expected = [torch.rand(8, dtype=torch.float32), torch.rand(1, dtype=torch.float32)]
    assert torch.equal(uniform.task_bn.bn.weight.float(), expected[0])
    assert torch.equal(uniform.msg_bn.weight.float(), expected[1])
    assert torch.equal(uniform.task_bn.bn.bias, torch.zeros(8, dtype=torch.float64))
    assert torch.equal(one.task_bn.bn.weight, torch.ones(8, dtype=torch.float64))
    for (name, p), q in zip(one.named_parameters(), uniform.parameters(), strict=True):
        if "bn" not in name:
            assert torch.equal(p, q), name  # nothing else moves


# ------------------------------------------------------------- per-agent statistics


@pytest.mark.parametrize("groups", [1, 2])
def test_per_agent_statistics_normalise_each_agents_rows_apart(groups):
    """Rows b * 2 + a are agent a's; the scale and shift stay shared over agents."""
    bn = GroupBatchNorm(groups, 3, split=2).double()
    with torch.no_grad():
        bn.bn.weight.copy_(torch.tensor([0.5, 1.0, 2.0] * groups))
        bn.bn.bias.copy_(torch.tensor([0.1, 0.0, -0.1] * groups))
    x = torch.randn(groups, 8, 3, dtype=torch.float64) * torch.tensor([1.0, 3.0, 0.5]) + 2
    x[:, 1::2] += 10  # agent 1's features sit far from agent 0's
    y = bn(x)
    mean = bn.bn.running_mean.view(groups, 2, 3)
    var = bn.bn.running_var.view(groups, 2, 3)
    for g in range(groups):
        for a in range(2):
            xa = x[g, a::2]
            by_hand = ((xa - xa.mean(0)) / torch.sqrt(xa.var(0, unbiased=False) + EPS)
                       * bn.bn.weight[3 * g:3 * g + 3] + bn.bn.bias[3 * g:3 * g + 3])
            torch.testing.assert_close(y[g, a::2], by_hand)
            torch.testing.assert_close(mean[g, a], 0.1 * xa.mean(0))
            torch.testing.assert_close(var[g, a], 0.9 + 0.1 * xa.var(0, unbiased=True))
    pooled = GroupBatchNorm(groups, 3).double()
    pooled.load_state_dict({k: v for k, v in bn.state_dict().items() if "running" not in k},
                           strict=False)
    assert not torch.allclose(pooled(x), y)


def test_per_agent_message_statistics_in_the_network():
    net = _net(game="multi-step", bn_stats="per-agent").train()
    b = 6
    incoming = torch.zeros(b, 2, 1, dtype=torch.float64)
    incoming[:, 0, 0] = torch.arange(b, dtype=torch.float64)  # agent 0 hears 0..5
    incoming[:, 1, 0] = 100.0 + 2 * torch.arange(b, dtype=torch.float64)  # agent 1: 100..110
    obs = torch.rand(b, 2, 1, 28, 28, dtype=torch.float64)
    net(obs, incoming, torch.full((b, 2), 10), None, step=2)
    assert isinstance(net.msg_bn, StepBatchNorm)
    torch.testing.assert_close(net.msg_bn.running_mean[2],
                               torch.tensor([0.25, 10.5], dtype=torch.float64))  # 0.1 * mean
    assert net.task_bn.bn.running_mean.shape == (2 * 8,)
    with pytest.raises(ProtocolscopeError, match="run all agents"):
        net.eval()(obs[:, :1], incoming[:, :1], torch.full((b, 1), 10), None, step=2,
                   agents=torch.zeros(b, 1, dtype=torch.long))


def test_population_members_match_single_runs_with_the_original_network():
    cfg = TrainConfig.from_preset("original", game="colour-digit", hidden=16, batch_size=8,
                                  target_update=2, eval_every=2, eval_episodes=20)
    singles = []
    for seed in (0, 1):
        one = dataclasses.replace(cfg, seed=seed)
        torch.manual_seed(seed)
        learner = Learner(one, one.make_game())
        gen = torch.Generator().manual_seed(seed)
        losses = []
        for epoch in range(3):
            if epoch == 2:
                learner.algorithm.sync_target(learner.net)
            losses.append(float(learner.train_epoch(gen)[0]))
        singles.append(losses)
    configs = [dataclasses.replace(cfg, seed=s) for s in (0, 1)]
    pop = Learner(configs, configs[0].make_game())
    gens = [torch.Generator().manual_seed(s) for s in (0, 1)]
    pops = [[], []]
    for epoch in range(3):
        if epoch == 2:
            pop.algorithm.sync_target(pop.net)
        losses, _ = pop.train_epoch(gens)
        for k in range(2):
            pops[k].append(float(losses[k]))
    for k in range(2):
        assert pops[k] == pytest.approx(singles[k], rel=1e-5)


# ----------------------------------------------------------------- receiver layout


def test_full_layout_puts_the_partners_message_in_the_partners_slot():
    net = _net(receiver_layout="full", message_bits=2)
    incoming = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]], dtype=torch.float64)
    got = net.message_features(incoming, step=1)
    # agent 0 heard agent 1 (slot 1), agent 1 heard agent 0 (slot 0); own slots zero
    assert got.tolist() == [[[0.0, 0.0, 1.0, 2.0], [3.0, 4.0, 0.0, 0.0]]]
    assert net.msg_fc.weight.shape == (1, 4, 8)


def test_full_layout_each_agent_reads_through_its_own_columns():
    """Zero the Linear rows of slot 1: agent 0, who reads slot 1, goes deaf."""
    net = _net(receiver_layout="full", message_bits=1).eval()
    with torch.no_grad():
        net.msg_fc.weight[:, 1] = 0.0
    obs = torch.rand(4, 2, 2, 28, 28, dtype=torch.float64)
    prev = torch.full((4, 2), 2)
    q = [net(obs, torch.full((4, 2, 1), v, dtype=torch.float64), prev, None, step=1)[0]
         for v in (0.0, 1.0)]
    torch.testing.assert_close(q[0][:, 0], q[1][:, 0])  # agent 0: deaf
    assert not torch.allclose(q[0][:, 1], q[1][:, 1])  # agent 1 reads slot 0


# ------------------------------------------------------------------------ the GRU


def test_torch7_gru_cell_by_hand():
    """GRU.lua: n = tanh(W_in x + b_in + W_hn (r * h) + b_hn); the reset gate acts
    before the recurrent matmul, where PyTorch's cell takes r * (W_hn h + b_hn)."""
    torch.manual_seed(0)
    cell = GroupGRUCell(1, 3, 2, "torch7").double()
    x, h = torch.randn(1, 4, 3, dtype=torch.float64), torch.randn(1, 4, 2, dtype=torch.float64)
    gi = x @ cell.w_ih + cell.b_ih
    w, b = cell.w_hh, cell.b_hh
    r = torch.sigmoid(gi[..., 0:2] + h @ w[..., 0:2] + b[..., 0:2])
    z = torch.sigmoid(gi[..., 2:4] + h @ w[..., 2:4] + b[..., 2:4])
    n = torch.tanh(gi[..., 4:6] + (r * h) @ w[..., 4:6] + b[..., 4:6])
    torch.testing.assert_close(cell(x, h), (1 - z) * n + z * h)
    torch.testing.assert_close(cell(x, None), cell(x, torch.zeros_like(h)))
    n0 = torch.tanh(gi[..., 4:6] + b[..., 4:6])  # the zero state: b_hn whole
    z0 = torch.sigmoid(gi[..., 2:4] + b[..., 2:4])
    torch.testing.assert_close(cell(x, None), (1 - z0) * n0)
    pytorch = GroupGRUCell(1, 3, 2).double()
    pytorch.load_state_dict(cell.state_dict())
    assert not torch.allclose(pytorch(x, h), cell(x, h))


def test_torch7_gru_reaches_the_network_and_changes_training():
    losses = {}
    for gru in ("pytorch", "torch7"):
        cfg = TrainConfig(game="multi-step", hidden=16, batch_size=8, gru=gru)
        torch.manual_seed(0)
        learner = Learner(cfg, cfg.make_game())
        assert learner.net.gru1.variant == gru and learner.net.gru2.variant == gru
        losses[gru] = float(learner.train_epoch(torch.Generator().manual_seed(0))[0])
    assert losses["pytorch"] != losses["torch7"]


# -------------------------------------------------------------- RIAL's receiver


def test_rial_one_hot_receiver_has_no_batch_norm_and_no_relu():
    net = _net(method="rial", message_bits=2, rial_receiver="one-hot", message_relu=True)
    assert not hasattr(net, "msg_bn") and not net.spec.message_relu
    assert net.msg_fc.weight.shape == (1, 4, 8)
    bits = torch.tensor([[[1.0, 0.0], [1.0, 1.0]]], dtype=torch.float64)  # indices 1 and 3
    assert net.message_features(bits, step=1).tolist() == [[[0, 1, 0, 0], [0, 0, 0, 1]]]
    assert net.message_features(bits, step=0).abs().sum() == 0  # nothing sent yet
    # DIAL keeps its batch norm and ReLU under the same settings
    dial = _net(method="dial", rial_receiver="one-hot", message_relu=True)
    assert hasattr(dial, "msg_bn") and dial.spec.message_relu


def test_rial_one_hot_receiver_reads_row_index_of_its_linear():
    """MsgNet(m) = W[index(m)] + b: changing row 2 moves only the agents that got 2."""
    net = _net(method="rial", message_bits=2, rial_receiver="one-hot").eval()
    obs = torch.rand(1, 2, 2, 28, 28, dtype=torch.float64)
    prev, pm = torch.full((1, 2), 2), torch.full((1, 2), 4)
    bits = torch.tensor([[[0.0, 1.0], [1.0, 0.0]]], dtype=torch.float64)  # indices 2 and 1
    before = net(obs, bits, prev, None, pm, step=1)[0]
    with torch.no_grad():
        net.msg_fc.weight[0, 2] += 1.0
    after = net(obs, bits, prev, None, pm, step=1)[0]
    assert not torch.allclose(before[:, 0], after[:, 0])
    torch.testing.assert_close(before[:, 1], after[:, 1])
    step0 = net(obs, bits, prev, None, pm, step=0)[0]
    with torch.no_grad():
        net.msg_fc.weight[0, 2] -= 1.0
    torch.testing.assert_close(step0, net(obs, bits, prev, None, pm, step=0)[0])


# ------------------------------------------------------------- the DRU's options


def test_dru_without_logistic_and_the_continuous_channel_by_hand():
    m = torch.tensor([[-1.0, 0.25, 3.0]])
    noise = torch.randn(m.shape, generator=torch.Generator().manual_seed(5))
    plain = DRU(0.5, logistic=False)
    got = plain(m, training=True, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(got, m + 0.5 * noise)  # no logistic: m + sigma * noise
    assert torch.equal(DRU(0.0, logistic=False)(m, training=True), m)
    assert torch.equal(plain(m, training=False), torch.tensor([[0.0, 1.0, 1.0]]))
    continuous = DRU(0.5, logistic=False, execution="continuous")
    assert torch.equal(continuous(m, training=False), m)  # the raw noiseless logit
    torch.testing.assert_close(DRU(0.5, execution="continuous")(m, training=False),
                               torch.sigmoid(m))
    with pytest.raises(ProtocolscopeError, match="execution"):
        DRU(execution="soft")
    assert TrainConfig(message_logistic=False).make_dru().logistic is False


def test_continuous_test_channel_trains_and_evaluates(tmp_path):
    cfg = TrainConfig(game="multi-step", n_steps=3, hidden=8, batch_size=8, epochs=4,
                      eval_every=4, eval_episodes=30, valid_episodes=0,
                      test_channel="continuous", message_logistic=False)
    result = train(cfg, tmp_path / "run", quiet=True)
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert json.loads((tmp_path / "run" / "config.json").read_text())["test_channel"] == (
        "continuous")
    default = evaluate(ckpt, episodes=30, seed=cfg.seed + 1000003)
    assert default["channel"] == "continuous"
    assert default["mean_reward"] == pytest.approx(result.history[-1]["test_reward"])
    discrete = evaluate(ckpt, episodes=200, channel="discrete")
    continuous = evaluate(ckpt, episodes=200, channel="continuous")
    assert discrete["channel"] == "discrete" and continuous["channel"] == "continuous"
    with pytest.raises(ProtocolscopeError, match="recalibrate"):
        evaluate(ckpt, channel="continuous", recalibrate=True)


def test_cli_evaluate_channel_continuous(capsys):
    ckpt = str(Path(__file__).resolve().parent.parent / "trained" / "multistep_dial"
               / "checkpoint.pt")
    assert main(["evaluate", ckpt, "--episodes", "50", "--channel", "continuous"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["channel"] == "continuous"
    assert main(["evaluate", ckpt, "--episodes", "50"]) == 0
    assert json.loads(capsys.readouterr().out)["channel"] == "discrete"  # its test_channel


# ------------------------------------------------------ Colour-Digit's first step


def test_colour_digit_first_step_allows_both_actions_unrewarded():
    zero = TrainConfig(game="colour-digit").make_game()
    free = TrainConfig(game="colour-digit", first_actions="all").make_game()
    batch = free.reset(3, torch.Generator().manual_seed(0))
    assert free.action_mask(batch, 0).all()
    assert zero.action_mask(batch, 0)[..., 1].any().item() is False
    assert free.action_mask(batch, 1).all() and zero.action_mask(batch, 1).all()
    reward, terminal = free.step(batch, 0, torch.ones(3, 2, dtype=torch.long))
    assert reward.tolist() == [0.0, 0.0, 0.0] and not terminal.any()


@pytest.mark.parametrize("method", ["dial", "rial"])
def test_full_layout_agent_alone_computes_what_it_computes_in_the_batch(method):
    """Decentralised execution (``agents=``): agent a alone still reads slot 1 - a."""
    extra = {"rial_receiver": "one-hot"} if method == "rial" else {}
    net = _net(method=method, receiver_layout="full", **extra).eval()
    gen = torch.Generator().manual_seed(2)
    obs = torch.rand(3, 2, 2, 28, 28, dtype=torch.float64, generator=gen)
    incoming = torch.randint(0, 2, (3, 2, 1), generator=gen).double()
    prev, pm = torch.full((3, 2), 2), torch.full((3, 2), 1)
    together = net(obs, incoming, prev, None, pm if method == "rial" else None, step=1)[0]
    for a in (0, 1):
        alone = net(obs[:, a:a + 1], incoming[:, a:a + 1], prev[:, a:a + 1], None,
                    pm[:, a:a + 1] if method == "rial" else None, step=1,
                    agents=torch.full((3, 1), a))[0]
        torch.testing.assert_close(alone[:, 0], together[:, a])


@pytest.mark.parametrize("preset,method", [("original", "rial"), ("first-release", "dial")])
def test_resume_with_a_preset_of_the_original_is_exact(tmp_path, preset, method):
    """Per-agent statistics, the full layout and GRU.lua's cell survive a checkpoint."""
    cfg = TrainConfig.from_preset(preset, game="colour-digit", method=method, hidden=8,
                                  batch_size=8, epochs=4, eval_every=2, eval_episodes=20,
                                  valid_episodes=0, target_update=3)
    train(cfg, tmp_path / "full", quiet=True)
    train(dataclasses.replace(cfg, epochs=2), tmp_path / "part", quiet=True)
    train(cfg, tmp_path / "part", resume=True, quiet=True)

    def rows(path):
        lines = (path / "metrics.csv").read_text().splitlines()
        return [line.split(",")[:1] + line.split(",")[2:] for line in lines]  # no wall_s

    assert rows(tmp_path / "part") == rows(tmp_path / "full")
    saved = json.loads((tmp_path / "full" / "config.json").read_text())
    assert all(saved[k] == v for k, v in PRESETS[preset].items())
