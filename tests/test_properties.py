"""Property-based tests (Hypothesis) of the record and the metrics.

* ``Episodes.from_arrays`` on random shapes and dtypes, matching or not: a valid record,
  or one ``ProtocolscopeError`` line; nothing else.
* ``save`` / ``load`` give back every array and the header.
* ``protocol_metrics`` on random valid records: every value a finite number or NaN
  (documented as "undefined" by each metric), within its bounds; never an exception.
* degenerate records: one episode, one message, every agent silent.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocolscope.analysis.metrics import (
    SILENT_SKIPS,
    distinct_messages,
    message_entropy,
    protocol_metrics,
)
from protocolscope.episodes import Episodes
from protocolscope.errors import ProtocolscopeError

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[
    HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
DTYPES = ("bool", "int8", "uint8", "int64", "float32", "float64")


def shape_near(shape, draw):
    """``shape`` itself, or with one axis changed or one dropped (a mismatch)."""
    how = draw(st.sampled_from(("same", "same", "bigger", "drop")))
    shape = list(shape)
    if how == "bigger" and shape:
        shape[draw(st.integers(0, len(shape) - 1))] += 1
    elif how == "drop" and len(shape) > 1:
        shape.pop()
    return tuple(shape)


@st.composite
def any_arrays(draw):
    """Arguments of ``from_arrays``: often valid, often not (shapes, dtypes, values)."""
    e, t, n, length = (draw(st.sampled_from((1, 2, 3, 0))), draw(st.integers(1, 3)),
                       draw(st.integers(1, 3)), draw(st.integers(1, 2)))
    dtype = draw(st.sampled_from(DTYPES))
    shape = draw(st.sampled_from(((e, t, n), (e, t, n, length)) * 3 + ((e, t), (e, t, n, 1, 1))))
    if dtype.startswith("float"):
        values = st.one_of(st.integers(-2, 3).map(float),
                           st.sampled_from((math.nan, math.inf, 0.5)))
    else:
        values = st.integers(0 if dtype in ("bool", "uint8") else -1, 1 if dtype == "bool" else 3)
    size = int(np.prod(shape))
    messages = np.array(draw(st.lists(values, min_size=size, max_size=size)),
                        dtype=dtype).reshape(shape)
    kwargs = {}
    if draw(st.booleans()):
        a_shape = shape_near((e, t, n), draw)
        kwargs["actions"] = np.array(draw(st.lists(st.integers(-1, 3), min_size=int(
            np.prod(a_shape)), max_size=int(np.prod(a_shape))))).reshape(a_shape)
    if draw(st.booleans()):
        kwargs["rewards"] = np.zeros(shape_near(draw(st.sampled_from(((e,), (e, t)))), draw))
    if draw(st.booleans()):
        r_shape = shape_near((e, t, n), draw)
        kwargs["received_from"] = np.array(draw(st.lists(st.integers(-1, n), min_size=int(
            np.prod(r_shape)), max_size=int(np.prod(r_shape))))).reshape(r_shape)
    if draw(st.booleans()):
        kwargs["features"] = {"f": np.zeros(shape_near(draw(st.sampled_from(
            ((e, n), (e, t, n)))), draw), dtype=draw(st.sampled_from(("int64", "float64"))))}
    return messages, kwargs


@SETTINGS
@given(any_arrays())
def test_from_arrays_gives_a_record_or_one_line(arrays):
    messages, kwargs = arrays
    try:
        ep = Episodes.from_arrays(messages, **kwargs)
    except ProtocolscopeError as err:
        assert str(err) and "\n" not in str(err)
        return
    assert ep.n_episodes == messages.shape[0]
    assert ep.messages.shape[:3] == ep.actions.shape
    assert ep.rewards.shape == ep.alive.shape == (ep.n_episodes, ep.n_steps)


@st.composite
def valid_records(draw, max_episodes=6):
    """Valid records: messages of V symbols, actions, a reward, a prefix of alive steps,
    and often who heard whom and a per-agent feature."""
    e, t, n, length = (draw(st.integers(1, max_episodes)), draw(st.integers(1, 4)),
                       draw(st.integers(1, 3)), draw(st.integers(1, 3)))
    vocab = draw(st.integers(1, 3))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    lengths = rng.integers(1, t + 1, size=e)
    alive = np.arange(t)[None, :] < lengths[:, None]
    kwargs = {"actions": rng.integers(0, draw(st.integers(1, 3)), size=(e, t, n)),
              "rewards": rng.normal(size=e), "alive": alive}
    if draw(st.booleans()):
        heard = rng.integers(-1, n, size=(e, t, n))
        heard[:, 0] = -1
        kwargs["received_from"] = heard
    if draw(st.booleans()):
        kwargs["features"] = {"f": rng.integers(0, draw(st.integers(1, 3)), size=(e, n)),
                              "g": rng.integers(0, 2, size=(e, t, n))}
    messages = rng.integers(0, vocab, size=(e, t, n, length))
    return Episodes.from_arrays(messages, vocab_size=vocab, meta={"note": "random"}, **kwargs)


@SETTINGS
@given(valid_records())
def test_save_load_round_trip(tmp_path_factory, ep):
    path = tmp_path_factory.mktemp("rt") / "ep.npz"
    ep.save(path)
    back = Episodes.load(path)
    for name in ("messages", "actions", "rewards", "alive", "messages_raw", "received"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ep, name), err_msg=name)
    if ep.received_from is None:
        assert back.received_from is None
    else:
        np.testing.assert_array_equal(back.received_from, ep.received_from)
    assert set(back.features) == set(ep.features)
    for key in ep.features:
        np.testing.assert_array_equal(back.features[key], ep.features[key])
    assert (back.game, back.method, back.meta, back.vocab_size) == (
        ep.game, ep.method, ep.meta, ep.vocab_size)


def _finite_or_nan(x):
    return isinstance(x, float) and (math.isfinite(x) or math.isnan(x))


@SETTINGS
@given(valid_records())
def test_every_metric_is_finite_or_nan_on_random_records(ep):
    pm = protocol_metrics(ep, n_shuffles=2, seed=0)
    assert pm.results or pm.skipped
    for name, r in pm.results.items():
        for x in (r.value, r.baseline_mean, r.baseline_std):
            assert _finite_or_nan(float(x)), (name, x)
        assert r.n_samples >= 1
        if r.unit == "score" and math.isfinite(r.value):
            assert -1 - 1e-9 <= r.value <= 1 + 1e-9, (name, r.value)
        if r.unit == "bits" and math.isfinite(r.value):
            assert -1e-9 <= r.value <= r.upper_bound + 1e-9, (name, r.value, r.upper_bound)
    for name, why in pm.skipped.items():
        assert isinstance(why, str) and why, name
    if "message_entropy" in pm.results:
        h = pm.results["message_entropy"]
        assert h.value == message_entropy(ep).value
        count = distinct_messages(ep).value
        assert 1 <= count <= min(h.n_samples, ep.vocab_size ** ep.message_length)


def test_one_episode_one_message():
    """One episode of one step, one agent, one symbol: entropy 0, one distinct message;
    what needs variation is skipped, saying why."""
    ep = Episodes.from_arrays(np.array([[[1]]]), actions=np.array([[[0]]]),
                              features={"f": np.array([[2]])})
    pm = protocol_metrics(ep, n_shuffles=2)
    assert pm.results["message_entropy"].value == 0.0
    assert pm.results["distinct_messages"].value == 1
    assert "speaker_consistency" in pm.skipped
    assert pm.skipped["signalling_information[f]"] == "feature 'f' is constant"


def test_every_agent_silent_skips_every_metric():
    """``received_from`` all -1: no message is heard; nothing is computed, each says why."""
    e, t, n = 4, 3, 2
    ep = Episodes.from_arrays(np.ones((e, t, n), dtype=int),
                              received_from=np.full((e, t, n), -1),
                              features={"f": np.arange(e * n).reshape(e, n) % 2})
    pm = protocol_metrics(ep, n_shuffles=2)
    assert pm.results == {}
    assert pm.skipped == dict.fromkeys(SILENT_SKIPS, "no message is heard in these episodes")
    one = protocol_metrics(ep, agent=1, n_shuffles=2)
    assert set(one.skipped.values()) == {"no message is heard in these episodes from agent 1"}
    with pytest.raises(ProtocolscopeError, match="agent must be None"):
        protocol_metrics(ep, agent=2)


def test_one_agent_silent_the_other_heard():
    """Agent 0 is heard at every later step, agent 1 never: pooled metrics use agent 0's
    messages only, and agent 1 alone is skipped."""
    e, t = 6, 2
    heard = np.full((e, t, 2), -1)
    heard[:, 1, 1] = 0  # agent 1 hears agent 0's message of step 0
    messages = np.zeros((e, t, 2), dtype=int)
    messages[:, 0, 0] = np.arange(e) % 2  # agent 0 says 0, 1, 0, 1, ...
    ep = Episodes.from_arrays(messages, received_from=heard)
    pm = protocol_metrics(ep, n_shuffles=2)
    assert pm.results["message_entropy"].value == pytest.approx(1.0)  # 0 and 1, equally often
    assert pm.results["distinct_messages"].value == 2
    assert protocol_metrics(ep, agent=1, n_shuffles=2).results == {}


def test_a_silent_record_is_described_not_refused(tmp_path):
    """``analyze``'s summary and ``report`` of a record where no message is heard (an
    early checkpoint whose agents end every episode at once) say so instead of failing."""
    from protocolscope.cli import main
    from protocolscope.reports.analyze import protocol_summary

    e, t, n = 4, 3, 2
    ep = Episodes.from_arrays(np.ones((e, t, n), dtype=int), actions=np.zeros((e, t, n), int),
                              received_from=np.full((e, t, n), -1),
                              features={"f": np.arange(e * n).reshape(e, n) % 2})
    text, metrics, figures = protocol_summary(ep)
    assert text.startswith("No message is heard in these episodes")
    assert metrics == {"mutual_information": None} and figures == {}
    ep.save(tmp_path / "silent.npz")
    assert main(["report", str(tmp_path / "silent.npz"), "--out", str(tmp_path / "r.html"),
                 "--shuffles", "2"]) == 0
    page = (tmp_path / "r.html").read_text()
    assert "No message is heard in these episodes: nothing to tabulate." in page
    assert "no message is heard in these episodes" in page  # the metrics' skip reason
