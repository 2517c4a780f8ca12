"""The original code's settings as options (docs/learners.md): each switch against a
hand-computed case, the presets, and that the defaults are untouched."""

import json
import math

import pytest
import torch
from conftest import td_trace

from protocolscope.algorithms import get_channel
from protocolscope.algorithms.qlearning import TargetStep, td_loss
from protocolscope.algorithms.rollout import rollout
from protocolscope.cli import main
from protocolscope.config import PRESETS, TrainConfig
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.evaluate import recalibrate_message_norm
from protocolscope.model.network import build_network
from protocolscope.sweep import parse_spec
from protocolscope.training.learner import Learner
from protocolscope.training.optim import Graves


def _small(**kw):
    base = dict(game="parity", hidden=16, eval_every=50, eval_episodes=200)
    base.update(kw)
    return TrainConfig(**base)


# ----------------------------------------------------------------- Graves optimiser


def test_graves_three_steps_on_two_parameters_by_hand():
    """f(x) = 0.5 * (a x0^2 + b x1^2): gradient (a x0, b x1); three steps by hand."""
    a, b, lr, d, eps = 2.0, -0.5, 0.1, 0.95, 0.01
    x = torch.nn.Parameter(torch.tensor([1.0, 3.0], dtype=torch.float64))
    opt = Graves([x], lr=lr, decay=d, eps=eps)
    ref = [1.0, 3.0]
    n, gb = [0.0, 0.0], [0.0, 0.0]
    trajectory = []
    for _ in range(3):
        opt.zero_grad()
        (0.5 * (a * x[0] ** 2 + b * x[1] ** 2)).backward()
        opt.step()
        trajectory.append(x.detach().tolist())
        for i, k in enumerate((a, b)):
            g = k * ref[i]
            n[i] = d * n[i] + (1 - d) * g * g
            gb[i] = d * gb[i] + (1 - d) * g
            ref[i] -= lr * g / math.sqrt(n[i] - gb[i] ** 2 + eps)
        assert x.detach().tolist() == pytest.approx(ref, rel=1e-12)
    # on paper, step 1 for x0 (g = 2): n = 0.2, gb = 0.1, sqrt(0.2 - 0.01 + 0.01) = 0.4472,
    # x0 = 1 - 0.1 * 2 / 0.4472 = 0.5528; for x1 (g = -1.5): n = 0.1125, gb = -0.075,
    # sqrt(0.1125 - 0.005625 + 0.01) = 0.3419, x1 = 3 + 0.15 / 0.3419 = 3.4387
    assert trajectory[0] == pytest.approx([0.5528, 3.4387], abs=1e-4)


def test_graves_steps_are_far_smaller_than_rmsprop_on_small_gradients():
    """eps = 0.01 inside the root: with gradients of 1e-4 the step is ~1000x smaller."""
    steps = {}
    for name in ("graves", "rmsprop"):
        x = torch.nn.Parameter(torch.zeros(1))
        opt = (Graves([x], lr=1e-3) if name == "graves"
               else torch.optim.RMSprop([x], lr=1e-3, alpha=0.99, eps=1e-8))
        x.grad = torch.full((1,), 1e-4)
        opt.step()
        steps[name] = abs(float(x.detach()))
    assert steps["rmsprop"] / steps["graves"] > 100


def test_optimizer_choice_reaches_the_learner():
    assert isinstance(Learner(_small(optimizer="graves"), _small().make_game()).optimizer, Graves)
    assert isinstance(Learner(_small(), _small().make_game()).optimizer, torch.optim.RMSprop)
    with pytest.raises(ProtocolscopeError, match="heavy-ball"):
        _small(optimizer="graves", momentum=0.9)
    adam = Learner(_small(optimizer="adam", adam_eps=1e-6), _small().make_game()).optimizer
    assert isinstance(adam, torch.optim.Adam) and adam.defaults["eps"] == 1e-6
    with pytest.raises(ProtocolscopeError, match="unknown optimizer"):
        _small(optimizer="sgd")
    with pytest.raises(ProtocolscopeError, match="adam_eps must be > 0"):
        _small(optimizer="adam", adam_eps=0.0)


@pytest.mark.parametrize("optimizer", ["graves", "adam"])
def test_optimizer_resumes_exactly(tmp_path, optimizer):
    from protocolscope.training.loop import train

    cfg = _small(optimizer=optimizer, epochs=100)
    whole = train(cfg, tmp_path / "whole", quiet=True)
    train(_small(optimizer=optimizer, epochs=50), tmp_path / "split", quiet=True)
    resumed = train(cfg, tmp_path / "split", resume=True, quiet=True)
    assert resumed.history[-1]["loss"] == whole.history[-1]["loss"]


# ----------------------------------------------------------------- batch norm at eval


def _image_net(**kw):
    cfg = TrainConfig(game="colour-digit", hidden=16, **kw)
    game = cfg.make_game()
    torch.manual_seed(0)
    return cfg, game, build_network(cfg, game)


def test_bn_eval_batch_uses_batch_statistics_and_leaves_running_ones_alone():
    _, game, running = _image_net()
    _, _, batch = _image_net(bn_eval="batch")
    batch.load_state_dict(running.state_dict())
    running.eval()
    batch.eval()
    obs = game.observe(game.reset(64, torch.Generator().manual_seed(0)), 0) * 3 + 1
    before = batch.task_bn.bn.running_mean.clone()
    z_run, z_batch = running.embed_task(obs), batch.embed_task(obs)
    assert not torch.allclose(z_run, z_batch)
    assert torch.equal(batch.task_bn.bn.running_mean, before)
    # by hand: the first layer's output normalised by its own mean and (biased) variance
    x = batch.task_fc1(batch.to_groups(obs.flatten(2)))[0]
    bn = batch.task_bn.bn
    normed = (x - x.mean(0)) / torch.sqrt(x.var(0, unbiased=False) + bn.eps)
    expected = torch.relu(batch.task_fc2(torch.relu(normed * bn.weight + bn.bias)[None]))
    torch.testing.assert_close(z_batch, expected)
    # one episode alone is normalised differently from the same episode in the batch
    assert not torch.allclose(batch.embed_task(obs[:2])[0, :2], z_batch[0, :2])


def test_bn_eval_does_not_change_training():
    losses = []
    for bn_eval in ("running", "batch"):
        cfg = TrainConfig(game="colour-digit", hidden=16, batch_size=8, bn_eval=bn_eval)
        torch.manual_seed(0)
        learner = Learner(cfg, cfg.make_game())
        losses.append(float(learner.train_epoch(torch.Generator().manual_seed(0))[0]))
    assert losses[0] == losses[1]


def test_bn_eval_batch_refused_by_decentralised_agents_and_recalibration():
    from protocolscope.interop.agents import AgentPolicy
    from protocolscope.model.dru import DRU

    cfg, game, net = _image_net(bn_eval="batch")
    with pytest.raises(ProtocolscopeError, match="bn_eval='running'"):
        AgentPolicy(net, 0, "dial")
    with pytest.raises(ProtocolscopeError, match="bn_eval='batch' never uses"):
        recalibrate_message_norm(net, game, "dial", DRU(2.0), episodes=8)


# ----------------------------------------------------------------- network switches


def test_message_relu_matches_the_textbook_message_net():
    """message_relu: z gets ReLU(Linear(BN(m))); checked against z materialised."""
    cfg = _small(game="switch", message_relu=True)
    game = cfg.make_game()
    torch.manual_seed(0)
    net = build_network(cfg, game).eval()
    with torch.no_grad():  # non-trivial batch norm statistics
        net.msg_bn.running_mean.uniform_(-1, 1)
    b, n = 5, game.n_agents
    gen = torch.Generator().manual_seed(3)
    obs = torch.randint(0, game.obs_size, (b, n), generator=gen)
    incoming = torch.rand(b, n, 1, generator=gen)
    prev = torch.randint(0, game.n_actions + 1, (b, n), generator=gen)
    q, m, _ = net(obs, incoming, prev, None, step=1)
    # textbook: materialise z, then the GRU's input projection
    off, table = net.lookup_offsets, net.lookup
    agents = torch.arange(n).expand(b, n)
    z = table[prev + off["action"]] + table[agents + off["agent"]] + table[obs + off["obs"]]
    bn = net.msg_bn
    m_norm = (incoming - bn.running_mean[1]) / torch.sqrt(bn.running_var[1] + bn.eps)
    m_norm = m_norm * bn.weight + bn.bias
    z = z + torch.relu(m_norm @ net.msg_fc.weight[0] + net.msg_fc.bias[0])
    h1 = net.gru1(z.reshape(1, b * n, -1), None)
    h2 = net.gru2(h1, None)
    out = net.out_fc2(torch.relu(net.out_fc1(h2))).reshape(b, n, -1)
    torch.testing.assert_close(q, out[..., : game.n_actions])
    # and the ReLU matters: the folded (linear) path gives another function
    linear = build_network(_small(game="switch"), game).eval()
    linear.load_state_dict(net.state_dict())
    assert not torch.allclose(linear(obs, incoming, prev, None, step=1)[0], q)


def test_input_bn_normalises_the_pixels_first():
    _, game, plain = _image_net()
    _, _, with_bn = _image_net(input_bn=True)
    assert hasattr(with_bn, "input_bn") and not hasattr(plain, "input_bn")
    assert with_bn.input_bn.bn.num_features == 2 * 28 * 28
    with_bn.train()
    obs = game.observe(game.reset(16, torch.Generator().manual_seed(0)), 0)
    x = with_bn.input_bn(with_bn.to_groups(obs.flatten(2)))[0]
    assert x.mean(0).abs().max() < 1e-4  # normalised per pixel (the affine is 1, 0)


# ----------------------------------------------------------------- targets and loss


def _dial_target_max(sigma: float, target_messages: str) -> torch.Tensor:
    cfg = _small(game="switch", sigma=sigma, target_messages=target_messages)
    game = cfg.make_game()
    torch.manual_seed(0)
    learner = Learner(cfg, game)
    with torch.no_grad():  # a target that differs from the online network
        for p in learner.target.parameters():
            p.add_(0.3 * torch.randn_like(p))
    channel = get_channel("dial", game.message_bits)
    target = TargetStep(learner.target, channel, target_messages == "own", message_q=False)
    trace = rollout(learner.net, game, 16, torch.Generator().manual_seed(1), channel=channel,
                    dru=learner.dru, epsilon=0.05, noisy_channel=True, observers=[target])
    return trace.extras["target_max"]


def test_target_messages_own_feeds_the_target_its_own_messages():
    online, own = _dial_target_max(2.0, "online"), _dial_target_max(2.0, "own")
    # step 0: nobody has sent anything yet, so both targets see the same inputs
    torch.testing.assert_close(online[0], own[0])
    assert not torch.allclose(online[1:], own[1:])


def test_target_messages_is_the_same_for_rial():
    cfgs = [_small(game="switch", method="rial", target_messages=t) for t in ("online", "own")]
    losses = []
    for cfg in cfgs:
        torch.manual_seed(0)
        losses.append(float(Learner(cfg, cfg.make_game()).train_epoch(
            torch.Generator().manual_seed(0))[0]))
    assert losses[0] == losses[1]


def test_rial_avg_q_bootstraps_both_heads_on_the_mean():
    # T=2, B=1, n=1; not terminal at t=0, terminal at t=1
    trace = td_trace(
        rewards=torch.tensor([[0.0], [1.0]]),
        alive=torch.tensor([[True], [True]]),
        terminal=torch.tensor([[False], [True]]),
        q_taken=torch.tensor([[[0.5]], [[0.2]]]),
        target_max=torch.tensor([[[9.0]], [[0.8]]]),
        qm_taken=torch.tensor([[[0.1]], [[0.3]]]),
        qm_target_max=torch.tensor([[[9.0]], [[0.4]]]),
    )
    separate = (0.8 - 0.5) ** 2 + (1 - 0.2) ** 2 + (0.4 - 0.1) ** 2 + (1 - 0.3) ** 2
    mean = (0.8 + 0.4) / 2
    averaged = (mean - 0.5) ** 2 + (1 - 0.2) ** 2 + (mean - 0.1) ** 2 + (1 - 0.3) ** 2
    assert td_loss(trace, 1.0).item() == pytest.approx(separate)
    assert td_loss(trace, 1.0, avg_q=True).item() == pytest.approx(averaged)


def _grads_after_one_epoch(monkeypatch, **kw):
    cfg = _small(**kw)
    torch.manual_seed(0)
    learner = Learner(cfg, cfg.make_game())
    seen = {}
    monkeypatch.setattr(learner.optimizer, "step",
                        lambda: seen.update(g=[p.grad.clone() for p in learner.net.parameters()
                                               if p.grad is not None]))
    learner.train_epoch(torch.Generator().manual_seed(0))
    return seen["g"]


def test_grad_clip_value_clamps_every_element(monkeypatch):
    free = _grads_after_one_epoch(monkeypatch, grad_clip=0.0)
    clamped = _grads_after_one_epoch(monkeypatch, grad_clip=0.0, grad_clip_value=1e-3)
    assert max(float(g.abs().max()) for g in free) > 1e-3
    for g, c in zip(free, clamped, strict=True):
        torch.testing.assert_close(c, g.clamp(-1e-3, 1e-3))


def test_loss_scale_scales_the_gradient(monkeypatch):
    full = _grads_after_one_epoch(monkeypatch, grad_clip=0.0)
    half = _grads_after_one_epoch(monkeypatch, grad_clip=0.0, loss_scale=0.5)
    for g, h in zip(full, half, strict=True):
        torch.testing.assert_close(h, 0.5 * g)


# ----------------------------------------------------------------- presets


def test_defaults_are_unchanged_by_the_new_fields():
    cfg = TrainConfig()
    assert (cfg.optimizer, cfg.bn_eval, cfg.message_relu, cfg.input_bn, cfg.target_messages,
            cfg.rial_avg_q, cfg.grad_clip, cfg.grad_clip_value, cfg.loss_scale) == (
        "rmsprop", "running", False, False, "online", False, 10.0, 0.0, 1.0)
    # a checkpoint written before these fields existed loads with the same behaviour
    old = {k: v for k, v in cfg.to_dict().items() if k not in PRESETS["original"]}
    assert TrainConfig.from_dict(old) == cfg


def test_preset_original_sets_the_combination_and_explicit_fields_win():
    cfg = TrainConfig.from_preset("original", game="colour-digit", optimizer="graves")
    assert cfg.optimizer == "graves"  # explicit
    for key, value in PRESETS["original"].items():
        if key != "optimizer":
            assert getattr(cfg, key) == value
    # a game without a setting keeps its default: multi-step allows every action anyway
    # and Switch has no pixels and more than two agents
    assert TrainConfig.from_preset("original", game="multi-step").first_actions == "zero"
    switch = TrainConfig.from_preset("original", game="switch")
    assert (switch.pixel_scale, switch.receiver_layout, switch.gru) == (1.0, "slot", "torch7")
    assert TrainConfig.from_preset("paper").optimizer == "graves"
    assert TrainConfig.from_dict({"preset": "paper", "lr": 1e-3}).lr == 1e-3
    with pytest.raises(ProtocolscopeError, match="unknown preset"):
        TrainConfig.from_preset("lua")


def test_cli_preset_records_every_field(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["train", "parity", "--preset", "original", "--no-message-relu",
                 "--grad-clip-value", "10", "--epochs", "20", "--eval-every", "20",
                 "--eval-episodes", "50", "--hidden", "8", "--out", str(out), "--quiet"])
    assert code == 0
    saved = json.loads((out / "config.json").read_text())
    assert saved["optimizer"] == "rmsprop" and saved["bn_eval"] == "batch"
    assert saved["message_relu"] is False  # explicit --no-message-relu wins over the preset
    assert saved["loss_scale"] == 0.5 and saved["threshold"] == 0.5
    # and the same run resumes from its config.json's fields, with or without the preset
    assert main(["train", "parity", "--preset", "original", "--no-message-relu",
                 "--epochs", "40", "--eval-every", "20", "--eval-episodes", "50",
                 "--hidden", "8", "--out", str(out), "--quiet", "--resume"]) == 0


def test_sweep_spec_accepts_a_preset():
    spec = parse_spec({"base": {"game": "parity", "epochs": 10},
                       "grid": {"preset": ["original", "paper"], "seed": [0]}})
    by_preset = {r.values["preset"]: r.config for r in spec.runs}
    assert by_preset["original"].bn_eval == "batch"
    assert by_preset["paper"].bn_eval == "running"
    assert by_preset["paper"].optimizer == "graves"
    with pytest.raises(ProtocolscopeError, match="unknown preset"):
        parse_spec({"base": {"game": "parity", "preset": "lua"}})
