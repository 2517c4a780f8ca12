"""Write the bad-input matrix of tests/error_matrix.py into docs/reliability.md.

Runs every cell through the CLI in this process, as tests/test_error_matrix.py does, and
replaces the table between the markers; that test fails when the committed table differs.

    python analysis/tools/error_matrix_table.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]  # analysis/
DOC = HERE.parent / "docs" / "reliability.md"


def main() -> int:
    sys.path.insert(0, str(HERE.parent / "tests"))
    import error_matrix as em

    with tempfile.TemporaryDirectory(prefix="error-matrix-") as tmp:
        fx = em.make_fixtures(Path(tmp) / "fixtures")
        rows = []
        for i, cell in enumerate(em.cells()):
            rows.append((cell, em.response(em.run_cell(cell, fx, Path(tmp) / f"cell{i}"))))
    em.write_table(DOC, em.table(rows))
    print(f"wrote {len(rows)} rows to {DOC}")
    return 0


if __name__ == "__main__":  # a sweep's worker processes import this module again
    sys.exit(main())
