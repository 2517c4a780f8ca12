"""The one-file textbook DIAL (protocolscope.algorithms.dial_textbook) against the fast
path: the Learner with method "dial" on Switch n=3, trained as the training loop trains
it (one thread, the run's generator seeded with its seed).

At the default TrainConfig (float32) the same seed gives the same initial weights bit
for bit and the same losses within 1e-6 over 50 epochs.  Not bit for bit: the fast path
folds the first GRU's input projection into its lookup table, so its gradients round
differently (~1e-10), and RMSProp's first steps, lr * g / (sqrt(v) + 1e-8), magnify that
for the few weights whose gradient is near 1e-8.  In float64 the rounding is gone: the
losses agree within 1e-12, and so do the message batch norm's running statistics and the
greedy test reward after training.
"""

import pytest
import torch

from protocolscope.algorithms import dial_textbook as book
from protocolscope.config import TrainConfig
from protocolscope.execution.evaluate import evaluate_network
from protocolscope.training.learner import Learner

EPOCHS = 50

#: the fast path's parameter of each of the textbook's weights (same values, other shapes)
FAST_NAMES = {"lookup": "lookup", "bn.weight": "msg_bn.weight", "bn.bias": "msg_bn.bias",
              "msg.weight": "msg_fc.weight", "msg.bias": "msg_fc.bias",
              **{f"{g}.{w}": f"{g}.{w}" for g in ("gru1", "gru2")
                 for w in ("w_ih", "w_hh", "b_ih", "b_hh")},
              "out1.weight": "out_fc1.weight", "out1.bias": "out_fc1.bias",
              "out2.weight": "out_fc2.weight", "out2.bias": "out_fc2.bias"}


@pytest.fixture
def one_thread():
    """As the training loop runs (``TrainConfig.threads``, 1): the same kernels each time."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def float64():
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(before)


def fast_path(config: TrainConfig, epochs: int) -> tuple[list[float], Learner]:
    """Each epoch's loss of the fast path, trained as the training loop trains it."""
    learner = Learner(config, config.make_game())  # seeds the initial weights
    generator = torch.Generator().manual_seed(config.seed)  # the run's stream
    losses = [learner.train_epoch(generator, epoch)[0].item() for epoch in range(epochs)]
    return losses, learner


def textbook(config: TrainConfig, epochs: int):
    """The textbook's (losses, theta, running statistics) at ``config``'s values."""
    return book.train(epochs=epochs, seed=config.seed, n_agents=config.make_game().n_agents,
                      batch_size=config.batch_size, hidden=config.hidden, lr=config.lr,
                      rms_alpha=config.rms_alpha, rms_eps=config.rms_eps,
                      grad_clip=config.grad_clip, gamma=config.gamma,
                      epsilon=config.epsilon, sigma=config.sigma,
                      target_update=config.target_update)


def max_difference(a: list[float], b: list[float]) -> float:
    return max(abs(x - y) for x, y in zip(a, b, strict=True))


def test_initial_weights_are_the_fast_paths(one_thread):
    config = TrainConfig(game="switch", method="dial", n_agents=3)
    torch.manual_seed(config.seed)
    theta = book.init_cnet(n_agents=3, hidden=config.hidden)
    net = Learner(config, config.make_game()).net
    assert [name for name, _ in net.named_parameters()] == [FAST_NAMES[k] for k in theta]
    for name, p in theta.items():  # the same order: the optimiser's and the clipping's
        assert torch.equal(p.detach().flatten(),
                           net.get_parameter(FAST_NAMES[name]).detach().flatten()), name


def test_textbook_losses_equal_the_fast_paths(one_thread):
    config = TrainConfig(game="switch", method="dial", n_agents=3)  # the defaults, seed 0
    losses, _ = fast_path(config, EPOCHS)
    book_losses, _, _ = textbook(config, EPOCHS)
    diff = max_difference(losses, book_losses)
    assert diff <= 1e-6, f"max loss difference {diff:.3g} over {EPOCHS} epochs"


def test_in_float64_the_textbook_is_the_fast_path_to_rounding(one_thread, float64):
    config = TrainConfig(game="switch", method="dial", n_agents=3, seed=3)
    losses, learner = fast_path(config, EPOCHS)
    book_losses, theta, running = textbook(config, EPOCHS)
    diff = max_difference(losses, book_losses)
    assert diff <= 1e-12, f"max loss difference {diff:.3g} over {EPOCHS} epochs"
    bn = learner.net.msg_bn
    torch.testing.assert_close(running["mean"], bn.running_mean, rtol=0, atol=1e-12)
    torch.testing.assert_close(running["var"], bn.running_var, rtol=0, atol=1e-12)
    game = config.make_game()
    fast = evaluate_network(learner.net, game, "dial", learner.dru, episodes=1000, seed=7)
    assert book.evaluate(theta, running, game, 1000, seed=7) == pytest.approx(
        fast["mean_reward"], abs=1e-12)
