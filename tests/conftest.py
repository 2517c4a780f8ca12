"""Shared fixtures: every test starts without ``PROTOCOLSCOPE_MNIST`` set."""

from __future__ import annotations

import pytest

from protocolscope.games.mnist import ENV_VAR


@pytest.fixture(autouse=True)
def _no_mnist_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tests use the embedded digits unless they set ``PROTOCOLSCOPE_MNIST`` themselves."""
    monkeypatch.delenv(ENV_VAR, raising=False)


def td_trace(rewards, alive, terminal, q_taken, **extras):
    """A :class:`~protocolscope.algorithms.rollout.Trace` of one action per agent whose
    Q-value is ``q_taken`` (T, B, n), with ``extras`` (``target_max``, RIAL's ``qm_taken``
    and ``qm_target_max``): what the TD losses read."""
    import torch

    from protocolscope.algorithms.rollout import Trace

    return Trace(batch=None, rewards=rewards, alive=alive, terminal=terminal,
                 scores=q_taken.unsqueeze(-1),
                 actions=torch.zeros(q_taken.shape, dtype=torch.long), extras=extras)
