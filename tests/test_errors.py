"""Bad input everywhere: one clear line on stderr, exit status 2, no traceback.

Each case here is a row of the table in docs/reliability.md.
"""

import gzip
import json

import pytest
import torch

from protocolscope import TrainConfig, train
from protocolscope.cli import main


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    run = root / "run"
    train(TrainConfig(game="parity", hidden=8, epochs=10, eval_every=10, eval_episodes=10),
          run, quiet=True)
    (root / "notes.pt").write_text("not a checkpoint")
    data = (run / "checkpoint.pt").read_bytes()
    (root / "truncated.pt").write_bytes(data[: len(data) // 3])
    bad_mnist = root / "mnist"
    bad_mnist.mkdir()
    for name in ("train-images-idx3-ubyte", "train-labels-idx1-ubyte",
                 "t10k-images-idx3-ubyte", "t10k-labels-idx1-ubyte"):
        (bad_mnist / (name + ".gz")).write_bytes(gzip.compress(b"\x00\x00\x08\x03garbage"))
    (root / "afile").write_text("x")
    (root / "bad_spec.toml").write_text('[base]\ngame = "parity"\nlearning_rate = 0.1\n')
    (root / "good_spec.toml").write_text('[base]\ngame = "parity"\nepochs = 10\n')
    (root / "nan_spec.toml").write_text('[base]\ngame = "parity"\n[grid]\nlr = [1e-3, nan]\n')
    # a checkpoint whose config says sigma = NaN (json writes it as NaN), alone and in a run
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    ckpt["config"] = json.dumps({**json.loads(ckpt["config"]), "sigma": float("nan")})
    torch.save(ckpt, root / "nan_config.pt")
    (root / "nanrun").mkdir()
    torch.save(ckpt, root / "nanrun" / "checkpoint.pt")
    return root


CASES = [
    # (id, argv with {root} placeholders, fragment of the message)
    ("unknown-game", ["train", "chess", "--out", "{root}/o1"], "unknown game 'chess'"),
    ("game-param-twice", ["train", "lewis", "--game-param", "n_objects=8", "--game-param",
                          "n_objects=4", "--out", "{root}/o60"], "n_objects is given twice"),
    ("bad-device", ["train", "parity", "--device", "gpu", "--out", "{root}/o61"],
     "device must be 'cpu', 'cuda' or 'cuda:N'"),
    ("unknown-method", ["train", "switch", "--method", "telepathy", "--out", "{root}/o2"],
     "invalid choice: 'telepathy'"),
    ("one-agent", ["train", "switch", "--agents", "1", "--out", "{root}/o3"], "n_agents must be"),
    ("zero-steps", ["train", "switch", "--steps", "0", "--out", "{root}/o4"], "n_steps must be"),
    ("negative-steps", ["train", "multi-step", "--steps", "-2", "--out", "{root}/o5"],
     "n_steps must be"),
    ("zero-bits", ["train", "multi-step", "--bits", "0", "--out", "{root}/o6"],
     "message_bits must be"),
    ("too-many-bits", ["train", "colour-digit", "--bits", "17", "--out", "{root}/o7"],
     "message_bits must be"),
    ("rial-bits", ["train", "multi-step", "--method", "rial", "--bits", "9", "--out", "{root}/o8"],
     "message_bits <= 8"),
    ("negative-sigma", ["train", "switch", "--sigma", "-1", "--out", "{root}/o9"],
     "sigma must be >= 0"),
    ("zero-epochs", ["train", "switch", "--epochs", "0", "--out", "{root}/o10"],
     "epochs must be a positive integer"),
    ("zero-batch", ["train", "switch", "--batch-size", "0", "--out", "{root}/o11"],
     "batch_size must be a positive integer"),
    ("zero-eval-episodes", ["train", "switch", "--eval-episodes", "0", "--out", "{root}/o12"],
     "eval_episodes must be a positive integer"),
    ("bad-epsilon", ["train", "switch", "--epsilon", "2", "--out", "{root}/o13"],
     "epsilon must be in [0, 1]"),
    ("bad-lr", ["train", "switch", "--lr", "-1", "--out", "{root}/o14"], "lr must be > 0"),
    ("option-not-in-game", ["train", "parity", "--agents", "3", "--out", "{root}/o15"],
     "has no option 'n_agents'"),
    ("not-an-int", ["train", "switch", "--epochs", "many", "--out", "{root}/o16"],
     "invalid int value"),
    ("missing-mnist-dir", ["train", "multi-step", "--mnist-dir", "{root}/nowhere", "--epochs",
                           "1", "--out", "{root}/o17"], "does not exist"),
    ("malformed-mnist", ["train", "multi-step", "--mnist-dir", "{root}/mnist", "--epochs", "1",
                         "--out", "{root}/o18"], "IDX"),
    ("unwritable-out", ["train", "parity", "--epochs", "1", "--out", "{root}/afile/sub"],
     "cannot create output directory"),
    ("existing-run", ["train", "parity", "--hidden", "8", "--epochs", "10", "--out",
                      "{root}/run"], "already holds a run"),
    ("resume-nothing", ["train", "parity", "--resume", "--out", "{root}/o21"],
     "nothing to resume"),
    ("resume-and-overwrite", ["train", "parity", "--resume", "--overwrite", "--out", "{root}/run"],
     "choose one of --resume and --overwrite"),
    ("negative-snapshots", ["train", "parity", "--snapshot-every", "-1", "--out", "{root}/o40"],
     "snapshot_every must be a non-negative integer"),
    ("unknown-ns-init", ["train", "switch", "--no-sharing", "--ns-init", "twins", "--out",
                         "{root}/o41"], "invalid choice: 'twins'"),
    ("ns-init-shared", ["train", "switch", "--ns-init", "copy", "--out", "{root}/o42"],
     "needs --no-sharing"),
    ("missing-checkpoint", ["evaluate", "{root}/missing.pt"], "no such checkpoint file"),
    ("foreign-checkpoint", ["evaluate", "{root}/notes.pt"], "notes.pt"),
    ("truncated-checkpoint", ["evaluate", "{root}/truncated.pt"], "truncated"),
    ("zero-eval", ["evaluate", "{root}/run/checkpoint.pt", "--episodes", "0"],
     "episodes must be a positive integer"),
    ("recalibrate-training", ["evaluate", "{root}/run/checkpoint.pt", "--recalibrate",
                              "--channel", "training"], "use it with channel='discrete'"),
    ("negative-sample", ["sample", "{root}/run/checkpoint.pt", "--episodes", "-5", "--out",
                         "{root}/e.npz"], "episodes must be a positive integer"),
    ("sample-unwritable", ["sample", "{root}/run/checkpoint.pt", "--episodes", "5", "--out",
                           "{root}/afile/e.npz"], "cannot write"),
    ("rollout-zero", ["rollout", "parity", "--episodes", "0"], "episodes must be a positive"),
    ("rollout-unknown", ["rollout", "poker"], "unknown game 'poker'"),
    ("capacity-sigma-zero", ["capacity", "--sigma", "0"], "sigma must be > 0"),
    ("capacity-sigma-inf", ["capacity", "--sigma", "inf"], "sigma must be a finite number"),
    ("capacity-sigma-nan", ["capacity", "--sigma", "1", "nan"], "sigma must be a finite number"),
    ("sigma-inf", ["train", "switch", "--sigma", "inf", "--out", "{root}/o50"],
     "sigma must be a finite number, got inf"),
    ("sigma-nan", ["train", "switch", "--sigma", "nan", "--out", "{root}/o51"],
     "sigma must be a finite number, got nan"),
    ("lr-nan", ["train", "switch", "--lr", "nan", "--out", "{root}/o52"],
     "lr must be a finite number, got nan"),
    ("rms-eps-zero", ["train", "switch", "--rms-eps", "0", "--out", "{root}/o53"],
     "rms_eps must be > 0"),
    ("checkpoint-seconds-inf", ["train", "parity", "--checkpoint-seconds", "inf", "--out",
                                "{root}/o54"], "checkpoint_seconds must be a finite number > 0"),
    ("zero-checkpoint-every", ["train", "parity", "--checkpoint-every", "0", "--out",
                               "{root}/o55"], "checkpoint_every must be a positive integer"),
    ("seed-too-big", ["evaluate", "{root}/run/checkpoint.pt", "--seed", "18446744073709551616"],
     "--seed: must be an integer in [0, 2**63)"),
    ("huge-batch", ["train", "switch", "--batch-size", "10000000", "--out", "{root}/o56"],
     "GiB of memory"),
    ("negative-warmup", ["bench", "--warmup", "-1"], "--warmup must be a non-negative integer"),
    ("nan-checkpoint-config", ["evaluate", "{root}/nan_config.pt"],
     "checkpoint config is not valid (sigma must be a finite number, got nan)"),
    ("resume-nan-config", ["train", "parity", "--resume", "--out", "{root}/nanrun"],
     "nanrun/checkpoint.pt: checkpoint config is not valid"),
    ("sweep-nan", ["sweep", "{root}/nan_spec.toml", "--out", "{root}/sw3"],
     "[grid] lr must be a finite number, got nan"),
    ("sweep-workers-zero", ["sweep", "{root}/good_spec.toml", "--out", "{root}/sw4",
                            "--workers", "0"], "workers must be a positive integer, got 0"),
    ("sweep-checkpoint-seconds-nan", ["sweep", "{root}/good_spec.toml", "--out", "{root}/sw5",
                                      "--checkpoint-seconds", "nan"],
     "checkpoint_seconds must be a finite number > 0, got nan"),
    ("plot-unwritable", ["plot", "{root}/run", "--out", "{root}/afile/f.png"],
     "cannot write"),
    ("capacity-plot-unwritable", ["capacity", "--plot", "{root}/afile/c.png"], "cannot write"),
    ("bench-json-unwritable", ["bench", "--json", "{root}/afile/b.json"], "cannot write"),
    ("analyze-unwritable", ["analyze", "{root}/run/checkpoint.pt", "--out", "{root}/afile/a"],
     "cannot create output directory"),
    ("sweep-unwritable", ["sweep", "{root}/good_spec.toml", "--out", "{root}/afile/sw"],
     "cannot create sweep directory"),
    ("unknown-command", ["fly"], "invalid choice: 'fly'"),
    ("sweep-unknown-key", ["sweep", "{root}/bad_spec.toml", "--out", "{root}/sw"],
     "learning_rate"),
    ("sweep-missing-spec", ["sweep", "{root}/nope.toml", "--out", "{root}/sw2"], "nope.toml"),
]


@pytest.mark.parametrize("case_id,argv,fragment", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gives_one_clear_line(files, capsys, case_id, argv, fragment):
    argv = [a.replace("{root}", str(files)) for a in argv]
    with pytest.raises(SystemExit) as exit_info:
        raise SystemExit(main(argv))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    last = err.splitlines()[-1]
    assert last.startswith("protocolscope: error: "), err
    assert fragment in last, last
    assert len(err.splitlines()) == 1, err


def test_debug_shows_the_traceback(files):
    from protocolscope.errors import ProtocolscopeError

    with pytest.raises(ProtocolscopeError):
        main(["--debug", "evaluate", str(files / "missing.pt")])


def test_at_least_twenty_cases():
    assert len(CASES) >= 20


def test_episodes_of_another_game_are_refused(files):
    from protocolscope import load_checkpoint, sample_episodes
    from protocolscope.analysis import digit_code_table, fit_switch_tree
    from protocolscope.errors import ProtocolscopeError

    parity = sample_episodes(load_checkpoint(files / "run" / "checkpoint.pt"), 20)
    with pytest.raises(ProtocolscopeError, match="from game 'parity'"):
        fit_switch_tree(parity)
    with pytest.raises(ProtocolscopeError, match="from game 'parity'"):
        digit_code_table(parity)


def test_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    from protocolscope import load_checkpoint
    from protocolscope.errors import ProtocolscopeError
    from protocolscope.training.learner import Learner

    cfg = TrainConfig(game="parity", hidden=8, epochs=40, eval_every=10, eval_episodes=10)
    original = Learner.train_epoch
    calls = []

    def poisoned(self, generator, epoch=None):
        loss, reward = original(self, generator, epoch)
        calls.append(1)
        return (loss * float("nan") if len(calls) > 25 else loss), reward

    monkeypatch.setattr(Learner, "train_epoch", poisoned)
    with pytest.raises(ProtocolscopeError, match="diverged: loss is nan at epoch 30"):
        train(cfg, tmp_path / "run", checkpoint_every=10, quiet=True)
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt").epoch == 20
