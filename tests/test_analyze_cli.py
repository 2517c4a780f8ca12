"""``protocolscope analyze`` and ``demo`` on tiny checkpoints trained inside the test."""

import json

import pytest

from protocolscope import TrainConfig, train
from protocolscope.cli import main


@pytest.mark.parametrize("game,method", [("switch", "dial"), ("multi-step", "dial"),
                                         ("colour-digit", "rial"), ("parity", "nocomm")])
def test_analyze_writes_protocol_figures_and_metrics(tmp_path, capsys, game, method):
    cfg = TrainConfig(game=game, method=method, hidden=16, epochs=10, eval_every=10,
                      eval_episodes=20, batch_size=8)
    train(cfg, tmp_path / "run", quiet=True)
    out = tmp_path / "analysis"
    assert main(["analyze", str(tmp_path / "run" / "checkpoint.pt"), "--out", str(out),
                 "--episodes", "200"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert "evaluation" in metrics and "mutual_information" in metrics
    for name in metrics["files"]:
        assert (out / name).is_file(), name
    text = (out / "protocol.txt").read_text()
    if game == "switch":
        assert "tree.png" in metrics["files"] and "fidelity" in text
    if game == "multi-step":
        assert "code_agent1.png" in metrics["files"]
        # DIAL: the activations before the channel by the meaning (the digit)
        sep = metrics["activations"]["separation"]
        assert sep["feature"] == metrics["mutual_information"]["state"]
        assert len(sep["eta_squared"]) == 1 and 0.0 <= sep["eta_squared"][0] <= 1.0
        assert f"The activations before the channel by {sep['feature']}" in text
    if game == "colour-digit":
        for agent in (1, 2):
            assert f"colour_digit_protocol_agent{agent}.png" in metrics["files"]
            verdict = metrics[f"colour_digit_protocol_agent{agent}"]["verdict"]
            assert f"Colour-digit protocol of agent {agent}: {verdict}" in text
        assert 0.0 <= metrics["colour_digit_value"] <= 1.0
        assert "worth at most" in text
    if method == "nocomm":
        assert "communication" not in metrics
    else:
        assert "communication" in metrics
    assert "wrote" in capsys.readouterr().out


def test_demo_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--epochs", "20"]) == 0
    printed = capsys.readouterr().out
    assert "Decision tree" in printed and "test normalised reward" in printed
    assert (out / "analysis" / "tree.png").is_file()
