"""Every command against every kind of bad input, generated from the CLI's own parser.

``error_matrix.py`` (beside this file) makes the cells; each runs in this process
through ``protocolscope.cli.main``.  A refused cell must exit 2 with exactly one line
on stderr, ``protocolscope: error: ...``, that quotes the bad value (and, for a number,
names the argument), and must leave every file as it was; an accepted cell
(``error_matrix.ACCEPTED``) must exit 0.  No cell may print a traceback.  The last test
checks that docs/reliability.md's table is what these cells do.
"""

import os
from pathlib import Path

import error_matrix as em
import pytest

CELLS = em.cells()
DOC = Path(__file__).resolve().parent.parent / "docs" / "reliability.md"
#: each cell's response line, as the docs table gives it, filled in as the cells run
RESPONSES: dict[str, str] = {}
AS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


@pytest.fixture(scope="module")
def fx(tmp_path_factory):
    return em.make_fixtures(tmp_path_factory.mktemp("matrix"))


def check(cell, outcome):
    """The assertions every cell must pass (see the module docstring)."""
    err = "\n".join(outcome.stderr)
    assert "Traceback" not in err, err
    assert outcome.changed == (), f"fixtures changed: {outcome.changed}"
    if cell.accepted:
        assert outcome.status == 0, err
        return
    assert outcome.status == 2, (outcome.status, err)
    assert len(outcome.stderr) == 1, err
    line = outcome.stderr[0]
    assert line.startswith("protocolscope: error: "), line
    assert outcome.created == (), f"a refused command wrote {outcome.created}"
    if cell.group in ("number", "threads", "spec") and cell.bad != "not TOML":
        assert any(name in line for name in em.names(cell)), line
        assert any(form in line for form in em.value_forms(outcome.value)), line
    else:
        assert outcome.value in line, line


@pytest.mark.parametrize("cell", CELLS, ids=[c.id for c in CELLS])
def test_cell(cell, fx, tmp_path):
    if cell.needs_permissions and AS_ROOT:
        pytest.skip("running as root: root reads and writes whatever the mode bits say")
    scratch = tmp_path / "scratch"
    outcome = em.run_cell(cell, fx, scratch)
    RESPONSES[cell.id] = em.response(cell, outcome, fx, scratch)
    check(cell, outcome)


def test_the_matrix_covers_every_command_and_kind():
    commands = {c.command for c in CELLS}
    parser_commands = set(em.subcommands()) - {"games"}  # games takes no argument
    assert commands == parser_commands
    for group, kinds in (("input", em.INPUTS), ("output", em.OUTPUTS), ("number", em.NUMBERS)):
        assert {c.bad for c in CELLS if c.group == group} == set(kinds)
    # the five cases of issue 30 are cells
    ids = {c.id for c in CELLS}
    assert {"report PATH [zip not ours]", "compare PATH [zip not ours]",
            "sample --out [already exists]", "train --threads [999]",
            "sweep epochs [-1]"} <= ids
    # every accepted cell is a cell (a stale entry would hide nothing, but mislead)
    assert {(c.command, c.arg, c.bad) for c in CELLS
            if c.accepted and c.group != "spec"} == em.ACCEPTED
    assert {(c.arg, c.bad) for c in CELLS if c.group == "spec" and c.accepted} == em.ACCEPTED_SPEC


def test_every_path_argument_is_typed():
    """A path argument without a PathArg type would escape the matrix: every argument whose
    metavar or name says it is a path must have one."""
    hints = ("DIR", "FILE", "CKPT", "PATH", ".toml", ".png", ".npz", ".html")
    for command, p in em.subcommands().items():
        for action in em._arguments(p):
            label = f"{action.metavar or ''} {action.dest}"
            if any(h in label for h in hints) or action.dest.endswith("_dir"):
                assert isinstance(action.type, em.PathArg), (command, action.dest)


def test_the_docs_table_is_the_matrix(fx, tmp_path):
    """docs/reliability.md's table equals what the cells do (run here, those that did not
    run above); ``python analysis/error_matrix_table.py`` rewrites it."""
    rows = []
    for i, cell in enumerate(c for c in CELLS if not c.needs_permissions):
        if cell.id not in RESPONSES:
            scratch = tmp_path / f"s{i}"
            RESPONSES[cell.id] = em.response(cell, em.run_cell(cell, fx, scratch), fx, scratch)
        rows.append((cell, RESPONSES[cell.id]))
    assert em.committed_table(DOC) == em.table(rows), (
        "docs/reliability.md is out of date: run python analysis/error_matrix_table.py")
