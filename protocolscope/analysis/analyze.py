"""Deprecated path of :mod:`protocolscope.reports.analyze` (``protocolscope analyze``), kept
for one release: importing a name from here warns and gives the new one.  Reports read run
directories and checkpoints, so they live above the analyses (:mod:`protocolscope.reports`)."""

from __future__ import annotations

from protocolscope.errors import moved_names

MOVED = dict.fromkeys(("analyze_checkpoint", "protocol_summary", "protocol_views",
                       "message_table_view"), "protocolscope.reports.analyze")
__getattr__ = moved_names(__name__, MOVED)
