"""``--device``: names are checked, a missing CUDA device is one line before anything is
written, checkpoints hold CPU tensors; the CUDA path itself runs where a GPU exists."""

import collections

import pytest
import torch

from protocolscope import TrainConfig, evaluate, load_checkpoint, sample_episodes, train
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.model.device import generator, on_device, resolve
from protocolscope.runs.checkpoint import _on_cpu

TINY = dict(game="parity", hidden=8, epochs=20, eval_every=10, eval_episodes=20)
no_cuda = not torch.cuda.is_available()


@pytest.mark.parametrize("name", ["gpu", "cuda:", "CPU", "cuda:x", ""])
def test_bad_device_names_are_refused(name):
    with pytest.raises(ProtocolscopeError, match="device must be 'cpu', 'cuda' or 'cuda:N'"):
        TrainConfig(device=name)


@pytest.mark.skipif(not no_cuda, reason="this machine has a CUDA device")
def test_missing_cuda_is_one_line_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "parity", "--epochs", "5", "--device", "cuda", "--out",
                 str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no CUDA device" in err[0] and "--device cpu" in err[0]
    assert not out.exists() or not any(out.iterdir())


def test_cpu_context_changes_nothing():
    """On the CPU the device context is a no-op: the generator draws what a plain
    ``torch.Generator`` with the same seed draws."""
    with on_device(resolve("cpu")):
        ours = torch.rand(5, generator=generator(3))
    assert torch.equal(ours, torch.rand(5, generator=torch.Generator().manual_seed(3)))


def test_checkpoint_tensors_are_moved_to_the_cpu_keeping_state_dict_metadata():
    net = torch.nn.BatchNorm1d(3)
    state = net.state_dict()
    moved = _on_cpu({"model": state, "rng": [torch.zeros(2)], "n": 3})
    assert isinstance(moved["model"], collections.OrderedDict)
    assert moved["model"]._metadata == state._metadata
    assert moved["n"] == 3 and moved["rng"][0].device.type == "cpu"


def test_evaluate_and_sample_accept_the_cpu_device(tmp_path):
    train(TrainConfig(**TINY), tmp_path / "run", quiet=True)
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert evaluate(ckpt, episodes=20, device="cpu") == evaluate(ckpt, episodes=20)
    a = sample_episodes(ckpt, n_episodes=10, device="cpu")
    b = sample_episodes(ckpt, n_episodes=10)
    assert (a.messages == b.messages).all()


@pytest.mark.skipif(no_cuda, reason="needs a CUDA device (analysis/bench/cuda_check.py)")
def test_cuda_training_checkpoints_load_on_the_cpu(tmp_path):
    train(TrainConfig(**TINY, device="cuda"), tmp_path / "run", quiet=True)
    data = torch.load(tmp_path / "run" / "checkpoint.pt", map_location=None,
                      weights_only=True)
    assert all(t.device.type == "cpu" for t in data["model"].values())
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    on_gpu = evaluate(ckpt, episodes=50, device="cuda")
    assert 0 <= on_gpu["normalised_reward"] <= 1
    assert sample_episodes(ckpt, n_episodes=10, device="cuda").n_episodes == 10
    train(TrainConfig(**{**TINY, "epochs": 30}, device="cuda"), tmp_path / "run",
          quiet=True, resume=True)


def test_causal_analyses_take_a_device(tmp_path, capsys):
    from protocolscope.analysis import causal_influence, message_ablation

    train(TrainConfig(**TINY), tmp_path / "run", quiet=True)
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert causal_influence(ckpt, n_episodes=20, device="cpu") == causal_influence(
        ckpt, n_episodes=20)
    assert message_ablation(ckpt, n_episodes=20, device="cpu") == message_ablation(
        ckpt, n_episodes=20)
    if no_cuda:
        with pytest.raises(ProtocolscopeError, match="no CUDA device"):
            causal_influence(ckpt, n_episodes=20, device="cuda")
        assert main(["analyze", str(tmp_path / "run" / "checkpoint.pt"), "--out",
                     str(tmp_path / "a"), "--device", "cuda"]) == 2
        assert "no CUDA device" in capsys.readouterr().err
        assert not (tmp_path / "a").exists()
    else:
        on_gpu = causal_influence(ckpt, n_episodes=20, device="cuda")
        assert on_gpu.n_events == causal_influence(ckpt, n_episodes=20).n_events
