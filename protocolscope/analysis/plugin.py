"""Deprecated name of :mod:`protocolscope.analysis.estimators` (the plug-in estimators), kept
for one release: importing a name from here warns and gives the estimator."""

from __future__ import annotations

from protocolscope.errors import moved_names

MOVED = dict.fromkeys(("as_labels", "entropy_bits", "mi_from_labels"),
                      "protocolscope.analysis.estimators")
__getattr__ = moved_names(__name__, MOVED)
