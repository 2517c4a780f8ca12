import pytest
import torch

from protocolscope.errors import ProtocolscopeError
from protocolscope.model.dru import DRU


def test_execution_thresholds_at_zero_by_default():
    dru = DRU(sigma=2.0)
    m = torch.tensor([-3.0, -1e-4, 0.0, 1e-4, 5.0])
    assert dru(m, training=False).tolist() == [0.0, 0.0, 0.0, 1.0, 1.0]


def test_threshold_option():
    dru = DRU(sigma=2.0, threshold=0.5)
    assert dru(torch.tensor([0.4, 0.6]), training=False).tolist() == [0.0, 1.0]


def test_training_is_noisy_logistic_with_sigma_std():
    sigma = 2.0
    dru = DRU(sigma=sigma)
    gen = torch.Generator().manual_seed(0)
    m = torch.full((200_000,), 0.7)
    out = dru(m, training=True, generator=gen)
    assert ((out > 0) & (out < 1)).all()
    logit = torch.logit(out.double())
    assert abs(float(logit.mean()) - 0.7) < 0.02
    assert abs(float(logit.std()) - sigma) < 0.02


def test_sigma_zero_is_plain_logistic():
    m = torch.linspace(-4, 4, 9)
    assert torch.allclose(DRU(sigma=0.0)(m, training=True), torch.sigmoid(m))


def test_same_generator_seed_same_noise():
    dru = DRU(sigma=1.0)
    m = torch.zeros(10)
    a = dru(m, True, torch.Generator().manual_seed(3))
    b = dru(m, True, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_gradient_passes_in_training_mode():
    m = torch.tensor([0.3, -1.2], requires_grad=True)
    out = DRU(sigma=2.0)(m, training=True, generator=torch.Generator().manual_seed(0))
    out.sum().backward()
    assert m.grad is not None and (m.grad > 0).all()
    # the gradient is that of the logistic at the noisy pre-activation
    assert torch.allclose(m.grad, out.detach() * (1 - out.detach()))


def test_negative_sigma_rejected():
    with pytest.raises(ProtocolscopeError, match="sigma"):
        DRU(sigma=-0.1)


def test_sigma_ramps_linearly_then_stays():
    from protocolscope.config import TrainConfig

    cfg = TrainConfig(game="switch", sigma=2.0, sigma_start=0.0, sigma_ramp=100)
    assert cfg.sigma_at(0) == 0.0
    assert cfg.sigma_at(25) == pytest.approx(0.5)
    assert cfg.sigma_at(100) == cfg.sigma_at(5000) == cfg.sigma_at(None) == 2.0
    assert TrainConfig(game="switch").sigma_at(0) == 2.0  # the paper: constant
    assert cfg.make_dru().sigma == 2.0  # evaluation's training channel: the final sigma


@pytest.mark.parametrize("fields, message", [
    ({"sigma_ramp": 10}, "and sigma_ramp .* go together"),
    ({"sigma_start": 0.0}, "and sigma_ramp .* go together"),
    ({"sigma_start": -1.0, "sigma_ramp": 10}, "sigma_start must be >= 0"),
    ({"sigma_start": 0.0, "sigma_ramp": 10, "method": "rial"},
     "only methods 'dial' and 'ppo' have"),
    ({"sigma_start": 0.0, "sigma_ramp": 10, "compile": True},
     "compile and sigma_ramp do not combine"),
])
def test_bad_sigma_ramps_are_one_line_errors(fields, message):
    from protocolscope.config import TrainConfig

    with pytest.raises(ProtocolscopeError, match=message):
        TrainConfig(game="switch", **fields)
