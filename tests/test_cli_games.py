"""The command line: ``--version``, ``games`` and ``rollout``, in-process and as a subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import protocolscope
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.games.mnist import ENV_VAR

ROOT = Path(__file__).resolve().parents[1]
GAME_NAMES = ["switch", "colour-digit", "multi-step", "parity", "lewis"]


SUBPROCESS_ARGS = {
    "version": ["--version"],
    "games": ["games"],
    "rollout": ["rollout", "parity", "--episodes", "200"],
    "unknown": ["rollout", "nope"],
}


@pytest.fixture(scope="module")
def cli_runs() -> dict[str, subprocess.CompletedProcess[str]]:
    """Run ``python -m protocolscope.cli`` once per case, all at the same time."""
    env = {k: v for k, v in os.environ.items() if k != ENV_VAR}
    procs = {
        key: subprocess.Popen(
            [sys.executable, "-m", "protocolscope.cli", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
        )
        for key, args in SUBPROCESS_ARGS.items()
    }
    runs = {}
    try:
        for key, proc in procs.items():
            out, err = proc.communicate(timeout=120)
            runs[key] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    return runs


# ================================================================= in-process
def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"protocolscope {protocolscope.__version__}"


def test_no_command_prints_help(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "usage: protocolscope" in out and "rollout" in out and "games" in out


def test_games_lists_every_game(capsys):
    assert main(["games"]) == 0
    lines = capsys.readouterr().out.splitlines()
    listed = [line.split(":")[0] for line in lines if not line.startswith(" ")]
    assert listed == [*GAME_NAMES, "mpe-speaker-listener", "mpe-reference"]
    text = "\n".join(lines)
    assert "n_agents (default 3)" in text and "message_bits (default 1)" in text


def test_rollout_parity(capsys):
    assert main(["rollout", "parity", "--episodes", "200", "--json"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].strip().startswith("parity: random policy")
    assert "oracle 1.000" in out[0]
    (row,) = json.loads(out[-1])
    assert row["game"] == "parity" and row["oracle_reward"] == 1.0
    assert abs(row["mean_reward"]) < 0.3  # random play is worth nothing in expectation
    assert row["normalised_reward"] == row["mean_reward"]


def test_rollout_is_seeded(capsys):
    main(["rollout", "switch", "--episodes", "300", "--seed", "5", "--json"])
    first = capsys.readouterr().out
    main(["rollout", "switch", "--episodes", "300", "--seed", "5", "--json"])
    assert capsys.readouterr().out == first


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["rollout", "nope"], "protocolscope: error: unknown game 'nope'; choose one of "
                              "switch, colour-digit, multi-step, parity, lewis, "
                              "mpe-speaker-listener, mpe-reference (a game from "
                              "outside protocolscope must be registered first: "
                              "protocolscope.games.register or an entry point of group "
                              "'protocolscope.games', docs/extending.md)"),
        (["rollout", "parity", "--episodes", "0"],
         "protocolscope: error: episodes must be a positive integer, got 0"),
        (["rollout", "colour-digit", "--mnist-dir", "/no/such/mnist", "--episodes", "5"],
         "protocolscope: error: MNIST directory /no/such/mnist does not exist"),
    ],
)
def test_errors_are_one_line(capsys, argv, message):
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.err == message + "\n"
    assert "Traceback" not in captured.err


def test_usage_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["rollout", "parity", "--episodes", "many"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("protocolscope: error: argument --episodes")
    assert err.count("\n") == 1


def test_debug_shows_the_exception():
    with pytest.raises(ProtocolscopeError, match="unknown game 'nope'"):
        main(["--debug", "rollout", "nope"])


# ================================================================= subprocess
def test_subprocess_version(cli_runs):
    result = cli_runs["version"]
    assert result.returncode == 0
    assert result.stdout.strip() == f"protocolscope {protocolscope.__version__}"


def test_subprocess_games(cli_runs):
    result = cli_runs["games"]
    assert result.returncode == 0 and result.stderr == ""
    for name in GAME_NAMES:
        assert f"\n{name}: " in "\n" + result.stdout


def test_subprocess_rollout_parity(cli_runs):
    result = cli_runs["rollout"]
    assert result.returncode == 0, result.stderr
    assert "parity: random policy" in result.stdout and "oracle 1.000" in result.stdout


def test_subprocess_unknown_game(cli_runs):
    result = cli_runs["unknown"]
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr.startswith("protocolscope: error: unknown game 'nope'")
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr


def test_every_train_config_field_has_a_documented_flag(capsys):

    from protocolscope.config import FIELD_HELP, config_fields

    fields = {f.name for f in config_fields()}
    assert fields - {"game", "method", "share_parameters"} <= set(FIELD_HELP)
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    for flag in ("--agents", "--steps", "--bits", "--sigma", "--momentum", "--no-sharing",
                 "--resume", "--overwrite", "--tensorboard", "--checkpoint-every"):
        assert flag in out
