"""The sweep's summary: one row per run of ``summary.csv``, read from its metrics.csv."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocolscope.runs.storage import atomic_write_text
from protocolscope.sweep.spec import SweepSpec, format_value
from protocolscope.sweep.task import RunResult

SUMMARY_FIELDS = ("status", "final_epoch", "final_test_normalised", "best_test_normalised",
                  "best_pt_epoch", "best_pt_test_normalised", "formed", "formed_drop",
                  "formed_p", "wall_s", "error")
#: the statuses of a run whose final checkpoint is there to test
_FINISHED = ("done", "skipped")
SUMMARY_FILE = "summary.csv"


@dataclass
class SweepResult:
    """What :func:`~protocolscope.sweep.run_sweep` did: the rows of ``summary.csv``."""

    spec: SweepSpec
    out_dir: Path
    rows: list[dict[str, Any]]
    summary_path: Path

    def count(self, status: str) -> int:
        return sum(row["status"] == status for row in self.rows)

    def formed(self) -> tuple[int, int]:
        """(runs whose protocol formed, runs tested): the ``formed`` column."""
        tested = [row["formed"] for row in self.rows if row.get("formed")]
        return sum(f == "yes" for f in tested), len(tested)


def one_line(message: str) -> str:
    """``message`` on one line (an error of a run, for the summary and stderr)."""
    return " ".join(message.split()) or "unknown error"


def metrics_summary(out: Path) -> dict[str, Any]:
    from protocolscope.runs.rundir import METRICS_FILE, read_metrics

    path = out / METRICS_FILE
    try:
        rows = read_metrics(path) if path.is_file() else []
    except OSError:
        rows = []
    if not rows:
        return {"final_epoch": "", "final_test_normalised": "", "best_test_normalised": "",
                "best_pt_epoch": "", "best_pt_test_normalised": "", "wall_s": ""}
    # best.pt's row: the first best validation (train.py keeps the first of equals); its
    # test figure is the honest one, where best_test_normalised selects on test
    valid = [r for r in rows if "valid_normalised" in r]
    best = max(valid, key=lambda r: r["valid_normalised"]) if valid else None
    return {"final_epoch": rows[-1]["epoch"],
            "final_test_normalised": f"{rows[-1]['test_normalised']:.6g}",
            "best_test_normalised": f"{max(r['test_normalised'] for r in rows):.6g}",
            "best_pt_epoch": best["epoch"] if best else "",
            "best_pt_test_normalised": f"{best['test_normalised']:.6g}" if best else "",
            "wall_s": f"{rows[-1]['wall_s']:.3f}"}


def formed_summary(run_dir: Path) -> dict[str, str]:
    """Whether the run's protocol formed (:func:`protocolscope.reports.runs.run_formed`):
    ``yes``/``no``, the shuffle ablation's drop and the test's p-value; blank for a run
    that sends nothing."""
    from protocolscope.reports.runs import run_formed

    test = run_formed(run_dir)
    if test is None:
        return {}
    return {"formed": "yes" if test.formed else "no", "formed_drop": f"{test.drop:.6g}",
            "formed_p": f"{test.p_value:.3g}"}


def result_of(name: str, out: Path, status: str, error: str = "") -> RunResult:
    """A run's result, its summary read from ``out`` (where its files are now)."""
    return RunResult(name=name, status=status, error=one_line(error) if error else "",
                     summary=metrics_summary(out))


def write_summary(spec: SweepSpec, out: Path, results: dict[str, RunResult]) -> SweepResult:
    """``out/summary.csv``, atomically: one row per run of ``spec``, in spec order."""
    rows = []
    for run in spec.runs:
        result = results[run.name]
        fields = {"status": result.status, "error": result.error, **result.summary}
        if result.status in _FINISHED:
            fields.update(formed_summary(out / run.name))
        rows.append({"run": run.name, **{k: format_value(v) for k, v in run.values.items()},
                     **{k: fields.get(k, "") for k in SUMMARY_FIELDS}})
    path = out / SUMMARY_FILE
    atomic_write_text(path, _csv_text(rows, ("run", *spec.keys, *SUMMARY_FIELDS)))
    return SweepResult(spec=spec, out_dir=out, rows=rows, summary_path=path)


def _csv_text(rows: Iterable[dict[str, Any]], fields: tuple[str, ...]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()
