"""Deprecated path of :mod:`protocolscope.reports.html_report` (``protocolscope report``),
kept for one release: importing a name from here warns and gives the new one.  Reports
read run directories and checkpoints, so they live above the analyses
(:mod:`protocolscope.reports`)."""

from __future__ import annotations

from protocolscope.errors import moved_names

MOVED = dict.fromkeys(
    ("KINDS", "DPI", "Section", "Report", "esc", "png_bytes", "img", "figure", "fmt", "table",
     "note", "pre", "render_page", "curve_section", "protocol_section", "metrics_section",
     "channel_section", "timeline_section", "report_kind", "record_report", "run_report",
     "analysis_report", "protocol_section_generic", "sweep_report", "build_report",
     "write_report"),
    "protocolscope.reports.html_report")
__getattr__ = moved_names(__name__, MOVED)
