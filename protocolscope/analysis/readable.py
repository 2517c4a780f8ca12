"""Results people can read: every analysis result prints as a short table, converts to
plain values, to a data frame, and renders in a notebook.

:class:`Readable` is mixed into each result dataclass.  A result says what its table is
by :meth:`Readable.as_table` (column names and rows); the default is one row per field that
holds a number, a string or a short list, arrays summarised by their shape.  From that
one table come ``str()`` (fixed-width text), ``_repr_html_`` (what Jupyter shows) and
``to_frame()`` (a pandas ``DataFrame``, when pandas is installed).  :func:`plain` is the
one JSON-safe conversion (numpy to Python, NaN to ``None``) that ``to_dict`` and the
report's ``metrics.json`` use.
"""

from __future__ import annotations

import dataclasses
import html
import math
from typing import Any

import numpy as np

from protocolscope.errors import require

#: a list longer than this is shown by its length in the default table
_SHORT = 8


def plain(value: Any) -> Any:
    """A JSON-safe copy of ``value``: dataclasses and mappings to dicts (string keys),
    tuples and arrays to lists, numpy scalars to Python ones, NaN and infinities to
    ``None``."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        if hasattr(value, "to_dict"):
            return value.to_dict()
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def format_cell(value: Any) -> str:
    """One table cell: floats to 4 significant digits, NaN and None as ``-``."""
    if value is None:
        return "-"
    if isinstance(value, bool | np.bool_):
        return str(bool(value))
    if isinstance(value, float | np.floating):
        return "-" if not math.isfinite(value) else f"{float(value):.4g}"
    if isinstance(value, np.ndarray):
        return f"array{tuple(value.shape)}"
    if isinstance(value, list | tuple) and len(value) > _SHORT:
        return f"[{len(value)} values]"
    if isinstance(value, list | tuple):
        return ", ".join(format_cell(v) for v in value)
    if isinstance(value, dict):
        return f"{{{len(value)} entries}}"
    return str(value)


def text_table(columns: list[str], rows: list[list[Any]], title: str = "") -> str:
    """Fixed-width text: a header line, a rule, one line per row (numbers right-aligned)."""
    cells = [[format_cell(v) for v in row] for row in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(columns)]
    numeric = [all(isinstance(r[i], int | float | np.number) and not isinstance(r[i], bool)
                   or r[i] is None for r in rows) and bool(rows) for i in range(len(columns))]

    def line(values: list[str]) -> str:
        return "  ".join(v.rjust(w) if num else v.ljust(w)
                         for v, w, num in zip(values, widths, numeric, strict=True)).rstrip()

    out = ([title] if title else []) + [line(columns), line(["-" * w for w in widths])]
    return "\n".join(out + [line(r) for r in cells])


def html_table(columns: list[str], rows: list[list[Any]], title: str = "") -> str:
    """The same table as HTML (escaped), for notebooks."""
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(format_cell(v))}</td>" for v in row)
                   + "</tr>" for row in rows)
    caption = f"<caption>{html.escape(title)}</caption>" if title else ""
    return f"<table>{caption}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


class Readable:
    """Mixin of the analysis results (module docstring)."""

    def as_table(self) -> tuple[list[str], list[list[Any]]]:
        """(columns, rows) of this result's table; the default: field | value."""
        rows = []
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, dict) and value and all(
                    not isinstance(v, dict | list | tuple | np.ndarray)
                    and not dataclasses.is_dataclass(v) for v in value.values()):
                rows += [[f"{f.name}[{k}]", v] for k, v in value.items()]
            elif dataclasses.is_dataclass(value):
                rows.append([f.name, type(value).__name__])
            else:
                rows.append([f.name, value])
        return ["field", "value"], rows

    def _title(self) -> str:
        return type(self).__name__

    def __str__(self) -> str:
        if hasattr(self, "to_text"):  # a result with its own text (clusters, a timeline)
            return self.to_text()
        columns, rows = self.as_table()
        return text_table(columns, rows, self._title())

    def _repr_html_(self) -> str:
        columns, rows = self.as_table()
        return html_table(columns, rows, self._title())

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable values (NaN becomes ``None``)."""
        return {f.name: plain(getattr(self, f.name))
                for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    def to_frame(self):
        """The table as a pandas ``DataFrame`` (pandas is optional)."""
        try:
            import pandas
        except ImportError:
            pandas = None
        require(pandas is not None, "to_frame needs pandas (pip install pandas); "
                                    "to_dict() gives the same values without it")
        columns, rows = self.as_table()
        return pandas.DataFrame(rows, columns=columns)
