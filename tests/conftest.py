"""Shared fixtures: every test starts without ``PROTOCOLSCOPE_MNIST`` set."""

from __future__ import annotations

import pytest

from protocolscope.games.mnist import ENV_VAR


@pytest.fixture(autouse=True)
def _no_mnist_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tests use the embedded digits unless they set ``PROTOCOLSCOPE_MNIST`` themselves."""
    monkeypatch.delenv(ENV_VAR, raising=False)
