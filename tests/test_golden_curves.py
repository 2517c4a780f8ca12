"""Restructuring the training code moves no number (tests/golden_curves.py)."""

import json

import pytest
from golden_curves import DATA, curves


@pytest.fixture(scope="module")
def now():
    return curves()


def test_every_golden_curve_is_bit_identical(now):
    golden = json.loads(DATA.read_text())
    assert sorted(now) == sorted(golden)
    for name in golden:
        assert now[name]["rows"] == golden[name]["rows"], name
        assert now[name]["weights"] == golden[name]["weights"], name
