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


def moved_names(module: str, moved: dict[str, str]):
    """A module ``__getattr__`` for names that moved (``moved``: name -> new module): the
    old import path still works for one release, with a ``DeprecationWarning``."""

    def __getattr__(name: str):
        if name in moved:
            import importlib
            import warnings

            warnings.warn(f"{module}.{name} moved to {moved[name]}.{name}",
                          DeprecationWarning, stacklevel=2)
            return getattr(importlib.import_module(moved[name]), name)
        raise AttributeError(f"module {module!r} has no attribute {name!r}")

    return __getattr__
