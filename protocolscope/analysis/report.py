"""Deprecated name of :mod:`protocolscope.reports.analyze` (``protocolscope analyze``),
kept for one release: importing a name from here warns and gives the new one.  The HTML
report is :mod:`protocolscope.reports.html_report`."""

from __future__ import annotations

from protocolscope.errors import moved_names

MOVED = dict.fromkeys(("analyze_checkpoint", "protocol_summary", "protocol_views",
                       "message_table_view"), "protocolscope.reports.analyze")
__getattr__ = moved_names(__name__, MOVED)
