"""The configuration in parts: core hyperparameters and the original code's differences
(protocolscope.config.OriginalCode), and train --help in argument groups."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from protocolscope.cli import main
from protocolscope.config import (
    FIELD_GROUPS,
    ORIGINAL_FIELDS,
    PRESETS,
    OriginalCode,
    TrainConfig,
    config_fields,
    core_fields,
)

TRAINED = Path(__file__).resolve().parents[1] / "trained"


def test_the_original_codes_switches_are_a_part_read_and_set_flat():
    cfg = TrainConfig(game="multi-step", target_bn="initial", pixel_scale=255.0, seed=3)
    assert cfg.original == OriginalCode(target_bn="initial", pixel_scale=255.0)
    assert cfg.target_bn == "initial" and cfg.pixel_scale == 255.0 and cfg.seed == 3
    assert dataclasses.replace(cfg, target_bn="batch").target_bn == "batch"
    assert dataclasses.replace(cfg, seed=4).original == cfg.original
    assert not set(core_fields()) & set(ORIGINAL_FIELDS)
    assert [f.name for f in config_fields()] == [*core_fields(), *ORIGINAL_FIELDS]
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        cfg.nope  # noqa: B018


def test_config_json_stays_flat_and_round_trips():
    cfg = TrainConfig.from_preset("original", game="colour-digit", seed=2)
    data = cfg.to_dict()
    assert "original" not in data and data["target_bn"] == "initial"
    assert set(data) == {f.name for f in config_fields()}
    assert TrainConfig.from_dict(data) == cfg
    assert TrainConfig.from_dict(json.loads(cfg.to_json())) == cfg


@pytest.mark.parametrize("run", sorted(p.parent.name for p in TRAINED.glob("*/config.json")))
def test_every_shipped_config_json_loads(run):
    data = json.loads((TRAINED / run / "config.json").read_text())
    cfg = TrainConfig.from_dict(data)
    assert cfg.to_dict() == {**cfg.to_dict(), **data}  # every saved value is the config's


def test_the_presets_set_the_original_part_and_a_few_core_settings():
    for name, settings in PRESETS.items():
        core = sorted(set(settings) - set(ORIGINAL_FIELDS))
        assert core == (["optimizer"] if name == "paper" else
                        ["grad_clip", "optimizer", "threshold"]), name


def test_every_setting_is_in_one_help_group(capsys):
    grouped = [name for names in FIELD_GROUPS.values() for name in names]
    assert sorted(grouped) == sorted(f.name for f in config_fields())
    assert set(next(n for g, n in FIELD_GROUPS.items() if g.startswith("original"))) == set(
        ORIGINAL_FIELDS)
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    titles = [line[:-1] for line in out.splitlines() if line.endswith(":") and
              not line.startswith(" ")]
    assert titles == ["options", *FIELD_GROUPS]
    with pytest.raises(SystemExit):
        main(["--help"])
    assert ("train agents with one of the 8 methods (dial, rial, nocomm, pg, gumbel, ppo, "
            "ppo-words, ppo-nocomm)") in " ".join(capsys.readouterr().out.split())
