"""Every command against every kind of bad input, generated from the CLI's own parser.

``error_matrix.py`` (beside this file) makes the cells; each runs in this process
through ``protocolscope.cli.main``.  A refused cell must exit 2 with exactly one line
on stderr, ``protocolscope: error: ...``, that quotes the bad value (and, for a number,
names the argument), and must leave every file as it was; an accepted cell
(``error_matrix.ACCEPTED``) must exit 0.  No cell may print a traceback.  The last test
checks that docs/reliability.md's table is what these cells do.
"""

from pathlib import Path

import error_matrix as em
import pytest

CELLS = em.cells()
DOC = Path(__file__).resolve().parent.parent / "docs" / "reliability.md"
#: each cell's response line, as the docs table gives it, filled in as the cells run
RESPONSES: dict[str, str] = {}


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
    outcome = em.run_cell(cell, fx, tmp_path / "scratch")
    RESPONSES[cell.id] = em.response(outcome)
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
    run above); ``python analysis/tools/error_matrix_table.py`` rewrites it."""
    rows = []
    for i, cell in enumerate(CELLS):
        if cell.id not in RESPONSES:
            RESPONSES[cell.id] = em.response(em.run_cell(cell, fx, tmp_path / f"s{i}"))
        rows.append((cell, RESPONSES[cell.id]))
    assert em.committed_table(DOC) == em.table(rows), (
        "docs/reliability.md is out of date: run python analysis/tools/error_matrix_table.py")


ISSUE_CASES = [  # the five cases that issue 30 found by hand, and what each says now
    (em.Cell("report", "PATH", "zip not ours", "input"),
     "foreign.npz: not a protocolscope episodes file (no header and no 'messages' array"),
    (em.Cell("compare", "PATH", "zip not ours", "input"),
     "foreign.npz: not a protocolscope episodes file (no header and no 'messages' array"),
    (em.Cell("sample", "--out", "already exists", "output"),
     "out.npz already exists; use --overwrite to replace it"),
    (em.Cell("train", "--threads", "999", "threads"),
     "--threads 999 is more than the"),
    (em.Cell("sweep", "epochs", "-1", "spec"),
     "spec.toml: [base] epochs must be a positive integer, got -1"),
]


@pytest.mark.parametrize("cell,fragment", ISSUE_CASES, ids=[c.id for c, _ in ISSUE_CASES])
def test_the_cases_of_issue_30(cell, fragment, fx, tmp_path):
    outcome = em.run_cell(cell, fx, tmp_path)
    assert outcome.status == 2 and len(outcome.stderr) == 1, outcome
    assert fragment in outcome.stderr[0], outcome.stderr[0]
    assert "run run" not in outcome.stderr[0]
    if cell.bad == "already exists":
        assert (tmp_path / "out.npz").read_text() == "an earlier output\n"


def test_a_torn_zip_is_one_line(fx, tmp_path, capsys):
    """A file that starts like a zip and is not one (zipfile.BadZipFile inside numpy)."""
    from protocolscope.cli import main

    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04" + b"\x00" * 40)
    for argv in (["report", str(bad), "--out", str(tmp_path / "r.html")],
                 ["compare", str(bad), str(fx.record)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err == f"protocolscope: error: {bad}: not a protocolscope episodes file " \
                      "(File is not a zip file)\n", err
