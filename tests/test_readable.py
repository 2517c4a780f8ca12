"""Results people can read (protocolscope.analysis.readable): str() is a short table,
to_dict() plain values, _repr_html_ a notebook table, to_frame() a data frame."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from protocolscope import make_game
from protocolscope.analysis import causal_influence, protocol_metrics
from protocolscope.analysis.readable import Readable, plain, text_table
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.play import play, record_episodes
from protocolscope.execution.policy import Policy
from tests.test_play import CopyingParity


def _copying_parity_record():
    policy = Policy(CopyingParity(), make_game("parity"), method="dial", name="copying")
    return record_episodes(policy, play(policy, 200, seed=0, record=True), "parity",
                           {"seed": 0})


@pytest.fixture(scope="module")
def episodes():
    return _copying_parity_record()


def test_plain_is_json_safe_and_exact():
    value = {1: np.float32(0.5), "a": (np.int64(3), math.nan), "b": np.array([1.0, np.inf])}
    assert plain(value) == {"1": 0.5, "a": [3, None], "b": [1.0, None]}
    json.dumps(plain(value), allow_nan=False)


def test_text_table_aligns_numbers_and_shows_missing_as_a_dash():
    text = text_table(["name", "x"], [["a", 1.23456], ["long name", None]])
    assert text.splitlines() == ["name           x", "---------  -----",
                                 "a          1.235", "long name      -"]


def test_protocol_metrics_print_as_a_table_of_every_metric(episodes):
    found = protocol_metrics(episodes, n_shuffles=5, seed=0)
    text = str(found)
    lines = text.splitlines()
    assert lines[1].split()[:4] == ["metric", "value", "baseline", "baseline"]
    names = [*found.results, *found.skipped]
    assert len(lines) == 3 + len(names)
    rows = {name: next(line for line in lines[3:] if line.startswith(name + " "))
            for name in names}
    # the copying speaker says its bit: all of H(bit), every shuffle far below
    info = found.results["signalling_information[bit]"]
    assert info.value == pytest.approx(info.upper_bound) and info.baseline_mean < 0.1
    assert rows["signalling_information[bit]"].split()[1] == f"{info.value:.4g}"
    assert len(text) < 3000 and "shuffled=" not in text
    html = found._repr_html_()
    assert html.startswith("<table>") and html.count("<tr>") == 1 + len(rows)
    json.dumps(found.to_dict(), allow_nan=False)


def test_every_result_type_is_readable(episodes):
    import protocolscope.analysis as analysis

    kinds = [getattr(analysis, name) for name in dir(analysis)
             if isinstance(getattr(analysis, name), type)
             and issubclass(getattr(analysis, name), Readable)]
    assert len(kinds) >= 15
    result = causal_influence(Policy(CopyingParity(), make_game("parity"), method="dial"),
                              100, policy="greedy")
    assert isinstance(result, Readable)
    text = str(result)
    assert "cic_bits" in text and text.splitlines()[0] == "CausalInfluence"
    assert result.to_dict()["cic_bits"] == 1.0
    assert "<td>cic_bits</td>" in result._repr_html_()


def test_to_frame_is_the_table_or_one_line_without_pandas(episodes, monkeypatch):
    found = protocol_metrics(episodes, n_shuffles=5, seed=0)
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(ProtocolscopeError, match="to_frame needs pandas"):
            found.to_frame()
    else:
        frame = found.to_frame()
        assert list(frame.columns) == found.as_table()[0]
        assert len(frame) == len(found.results) + len(found.skipped)
    import builtins

    real = builtins.__import__

    def no_pandas(name, *args, **kwargs):
        if name == "pandas":
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pandas)
    with pytest.raises(ProtocolscopeError, match="to_frame needs pandas"):
        found.to_frame()
