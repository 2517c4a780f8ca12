"""Every checkpoint in trained/ loads and evaluates to what its metrics.csv says."""

import csv
from pathlib import Path

import pytest

from protocolscope import evaluate, load_checkpoint
from protocolscope.runs.rundir import read_record, segments
from protocolscope.runs.storage import cpu_kind
from protocolscope.training.loop import EVAL_SEED_OFFSET

TRAINED = Path(__file__).resolve().parent.parent / "trained"
CHECKPOINTS = sorted(TRAINED.glob("*/checkpoint.pt"))


def test_trained_directory_is_listed():
    readme = (TRAINED / "README.md").read_text()
    for path in CHECKPOINTS:
        assert path.parent.name in readme, f"{path.parent.name} missing from trained/README.md"
        assert (path.parent / "command.txt").is_file()
        assert (path.parent / "metrics.csv").is_file()


@pytest.mark.parametrize("path", CHECKPOINTS, ids=[p.parent.name for p in CHECKPOINTS])
def test_checkpoint_reproduces_its_final_evaluation(path):
    if path.parent.name.startswith("mpe_"):
        pytest.importorskip("mpe2", reason="pip install 'protocolscope[mpe]'")
    ckpt = load_checkpoint(path)
    with open(path.parent / "metrics.csv", encoding="utf-8") as fh:
        last = list(csv.DictReader(fh))[-1]
    assert int(last["epoch"]) == ckpt.epoch
    # the final evaluation of training: same episodes, same seed -> the same number
    cfg = ckpt.config
    result = evaluate(ckpt, episodes=cfg.eval_episodes, seed=cfg.seed + EVAL_SEED_OFFSET)
    # bit for bit on the kind of CPU that trained it; another kind's rounding can flip a
    # near-tied greedy action: mpe_reference_nocomm (Intel AVX-512) gives -9.881633 on
    # an AMD AVX-512 core against its -9.884060, 0.025 % (every other checkpoint exact)
    kinds = {seg.get("cpu") for seg in segments(read_record(path.parent))}
    tolerance = dict(abs=1e-6) if kinds == {cpu_kind()} else dict(rel=1e-3, abs=1e-6)
    assert result["mean_reward"] == pytest.approx(float(last["test_reward"]), **tolerance)


@pytest.mark.parametrize("path", CHECKPOINTS, ids=[p.parent.name for p in CHECKPOINTS])
def test_a_shipped_run_names_its_inputs_inside_the_repository(path):
    """A run started from another (``init_from``) names it by a path of this repository,
    in its config.json and in its checkpoint, so a user can follow it."""
    import json

    saved = json.loads((path.parent / "config.json").read_text()).get("init_from")
    assert load_checkpoint(path).config.init_from == saved
    if saved is not None:
        assert not Path(saved).is_absolute() and (TRAINED.parent / saved).is_file(), saved
