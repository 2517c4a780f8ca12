"""Episodes: sampling is deterministic, the record round-trips through .npz."""

import numpy as np
import pytest

from protocolscope import TrainConfig, train
from protocolscope.cli import main
from protocolscope.episodes import ARRAYS, Episodes
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.play import sample_episodes


@pytest.fixture(scope="module")
def switch_ckpt():
    cfg = TrainConfig(game="switch", hidden=16, epochs=20, eval_every=20, eval_episodes=20)
    return train(cfg, quiet=True).checkpoint


def test_shapes_and_state(switch_ckpt):
    ep = sample_episodes(switch_ckpt, n_episodes=200, seed=1)
    e, t, n = 200, 6, 3
    assert ep.actions.shape == (e, t, n)
    assert ep.messages.shape == (e, t, n, 1) and ep.messages.dtype == np.uint8
    assert set(np.unique(ep.messages)) <= {0, 1}
    assert ep.messages_raw.shape == (e, t, n, 1)
    assert ep.q_values.shape == (e, t, n, 2)
    assert ep.rewards.shape == (e, t) and ep.alive.shape == (e, t)
    assert ep.state["in_room"].shape == (e, t) and ep.state["visited"].shape == (e, t, n)
    # discrete channel: what was sent is the sign of the raw output
    alive = ep.alive[:, :, None, None]
    assert np.array_equal(ep.messages * alive, (ep.messages_raw > 0) * alive)


def test_same_seed_same_record(switch_ckpt):
    a = sample_episodes(switch_ckpt, 300, seed=4)
    b = sample_episodes(switch_ckpt, 300, seed=4)
    for name in ARRAYS:
        assert np.array_equal(getattr(a, name), getattr(b, name))
    c = sample_episodes(switch_ckpt, 300, seed=5)
    assert not np.array_equal(a.state["in_room"], c.state["in_room"])


def test_training_channel_is_noisy(switch_ckpt):
    ep = sample_episodes(switch_ckpt, 200, channel="training")
    received = ep.received[ep.alive][..., 0]
    assert ((received > 0) & (received < 1)).any()


def test_save_load_round_trip(switch_ckpt, tmp_path):
    ep = sample_episodes(switch_ckpt, 100)
    ep.save(tmp_path / "e.npz")
    back = Episodes.load(tmp_path / "e.npz")
    assert back.game == "switch" and back.meta["seed"] == 0
    for name in ARRAYS:
        assert np.array_equal(getattr(ep, name), getattr(back, name))
    assert np.array_equal(ep.state["visited"], back.state["visited"])


def test_load_refuses_foreign_files(tmp_path):
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(ProtocolscopeError, match="not a protocolscope episodes file"):
        Episodes.load(tmp_path / "x.npz")
    (tmp_path / "y.npz").write_text("nope")
    with pytest.raises(ProtocolscopeError, match="y.npz"):
        Episodes.load(tmp_path / "y.npz")


def test_cli_sample(switch_ckpt, tmp_path, capsys):
    from protocolscope.runs.checkpoint import save_checkpoint

    path = tmp_path / "c.pt"
    save_checkpoint(path, switch_ckpt.config, switch_ckpt.net, switch_ckpt.epoch)
    assert main(["sample", str(path), "--episodes", "50", "--out", str(tmp_path / "s.npz")]) == 0
    assert Episodes.load(tmp_path / "s.npz").n_episodes == 50
    assert "wrote 50 episodes" in capsys.readouterr().out
