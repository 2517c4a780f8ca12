"""Restructuring the training code moves no number (tests/golden_curves.py)."""

import json

import pytest
from golden_curves import DATA, cpu_key, curves


@pytest.fixture(scope="module")
def golden():
    entries = json.loads(DATA.read_text())
    if cpu_key() not in entries:
        pytest.skip(f"no golden curves for this CPU ({cpu_key()}; the file has "
                    f"{', '.join(entries)}): write them at fdc7f62 with tests/golden_curves.py")
    return entries[cpu_key()]


def _without_loss(rows):
    return [{k: v for k, v in row.items() if k != "loss"} for row in rows]


def test_every_golden_curve_is_bit_identical(golden):
    """Weights and evaluations bit for bit; the logged loss (a mean that the
    algorithm-per-file change reduces in another order) within 1e-6: on the AVX-512
    machine the Colour-Digit RIAL population's differs from fdc7f62's in the last bit
    of a float32 (0x1.364c3cp+5 against 0x1.364c38p+5) while its weights are identical."""
    now = curves()
    assert sorted(now) == sorted(golden)
    for name in golden:
        assert _without_loss(now[name]["rows"]) == _without_loss(golden[name]["rows"]), name
        assert now[name]["weights"] == golden[name]["weights"], name
        for a, b in zip(now[name]["rows"], golden[name]["rows"], strict=True):
            assert float.fromhex(a["loss"]) == pytest.approx(float.fromhex(b["loss"]),
                                                              rel=1e-6), name
