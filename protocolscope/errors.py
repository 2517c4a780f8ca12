"""The one exception type that protocolscope raises for bad input.

The CLI turns a :class:`ProtocolscopeError` into a single line on stderr and a
non-zero exit code; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class ProtocolscopeError(ValueError):
    """Bad input: an unknown name, an impossible option, an unreadable file."""


def require(condition: bool, message: str) -> None:
    """Raise :class:`ProtocolscopeError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise ProtocolscopeError(message)

