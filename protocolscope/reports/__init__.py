"""The layer above the analyses: what reads run directories and checkpoints, plays them
through the policy contract into episode records, hands the records to
:mod:`protocolscope.analysis` and writes what it finds.

* :mod:`~protocolscope.reports.analyze`: ``protocolscope analyze`` (one checkpoint's
  protocol, its files);
* :mod:`~protocolscope.reports.html_report`: ``protocolscope report`` (one HTML page of a
  run, a sweep or a record);
* :mod:`~protocolscope.reports.runs`: protocols across runs (``protocolscope compare``)
  and over a run's snapshots (``protocolscope timeline``).

The analyses themselves never read a run directory (tests/test_import_graph.py).
"""
