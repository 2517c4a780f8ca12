"""The bad-input matrix: every command's path and numeric arguments, and every sweep spec
field, against every kind of bad value, generated from the command line's own parser.

``tests/test_error_matrix.py`` runs each :class:`Cell` through
:func:`protocolscope.cli.main` in-process and checks its :class:`Outcome`;
``analysis/tools/error_matrix_table.py`` writes the outcomes into docs/reliability.md.
Nothing here names a command or an argument: a path argument is found by its
:class:`~protocolscope.cli.PathArg` type, a numeric one by its type (``int``, ``float``,
``seed_value``, ``seed_list``), a spec field by :data:`protocolscope.sweep.FIELD_TYPES`.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import math
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocolscope import cli
from protocolscope.cli import PathArg, build_parser, machine_cores, seed_list, seed_value
from protocolscope.games import GAMES
from protocolscope.sweep import FIELD_TYPES

#: the bad values of a numeric option or spec field
NUMBERS = ("0", "-1", "nan", "inf", "1e308", "abc")
#: what can be wrong with a path that a command reads
INPUTS = ("missing", "empty file", "truncated checkpoint", "zip not ours", "npz wrong keys",
          "npz newer schema", "directory for a file", "file for a directory", "no read permission")
#: what can be wrong with a path that a command writes
OUTPUTS = ("already exists", "under a file", "under /proc", "300-character name",
           "read-only directory")
#: option values that keep a command cheap when the cell under test lets it run
CHEAP = {"epochs": "1", "hidden": "4", "batch_size": "2", "eval_every": "1",
         "eval_episodes": "2", "episodes": "8", "shuffles": "2", "timeline_episodes": "4",
         "repeats": "1", "warmup": "0"}
#: flags that keep a command cheap
CHEAP_FLAGS = ("quiet", "no_causal", "no_report", "quick")
#: the cheapest game, the one every cell trains unless its option belongs to another game
GAME = "parity"
NUMERIC_TYPES = (int, float, seed_value, seed_list)
#: cells whose value is valid: the command runs (exit 0).  Each is a decision, made here
#: once: ``0`` is a legal setting or switches a feature off (``--snapshot-every 0``,
#: ``--valid-episodes 0``, ``--shuffles 0``: no baselines), a negative execution threshold
#: is legal, ``--checkpoint-seconds 1e308`` means "never by time", and rerunning a sweep
#: into its directory resumes it.  Every other cell must be refused.
ACCEPTED = {
    ("train", "--seed", "0"), ("train", "--seeds", "0"), ("train", "--snapshot-every", "0"),
    ("train", "--checkpoint-seconds", "1e308"), ("train", "--sigma", "0"),
    ("train", "--threshold", "0"), ("train", "--threshold", "-1"), ("train", "--epsilon", "0"),
    ("train", "--gamma", "0"), ("train", "--momentum", "0"), ("train", "--rms-alpha", "0"),
    ("train", "--graves-decay", "0"), ("train", "--grad-clip", "0"),
    ("train", "--grad-clip-value", "0"), ("train", "--valid-episodes", "0"),
    ("train", "--entropy-coef", "0"), ("train", "--value-coef", "0"),
    ("train", "--epsilon-decay", "0"), ("train", "--sigma-ramp", "0"),
    ("train", "--gae-lambda", "0"),
    ("rollout", "--seed", "0"), ("evaluate", "--seed", "0"), ("sample", "--seed", "0"),
    ("analyze", "--seed", "0"), ("report", "--seed", "0"), ("report", "--shuffles", "0"),
    ("compare", "--seed", "0"), ("timeline", "--seed", "0"), ("demo", "--seed", "0"),
    ("crossplay", "--seed", "0"), ("teach", "--seed", "0"),
    ("bench", "--warmup", "0"),
    ("sweep", "--checkpoint-seconds", "1e308"), ("sweep", "--snapshot-every", "0"),
    ("sweep", "--out", "already exists"),
}
#: spec fields whose value is valid (as :data:`ACCEPTED`)
ACCEPTED_SPEC = {
    ("seed", "0"), ("sigma", "0"), ("threshold", "0"), ("threshold", "-1"), ("epsilon", "0"),
    ("gamma", "0"), ("momentum", "0"), ("rms_alpha", "0"), ("graves_decay", "0"),
    ("grad_clip", "0"), ("grad_clip_value", "0"), ("valid_episodes", "0"),
    ("entropy_coef", "0"), ("value_coef", "0"), ("epsilon_decay", "0"), ("gae_lambda", "0"),
    ("sigma_ramp", "0"),
}


@dataclass(frozen=True)
class Cell:
    """One bad input: ``command``'s argument ``arg`` (a flag, a metavar or a spec field)
    given the bad value ``bad``; ``group`` is input, output, number, threads or spec."""

    command: str
    arg: str
    bad: str
    group: str

    @property
    def id(self) -> str:
        return f"{self.command} {self.arg} [{self.bad}]"

    @property
    def accepted(self) -> bool:
        if self.group == "spec":
            return (self.arg, self.bad) in ACCEPTED_SPEC
        return (self.command, self.arg, self.bad) in ACCEPTED

    @property
    def needs_permissions(self) -> bool:
        """Cells about mode bits, which root ignores: :func:`run_cell` runs them as
        ``nobody`` when it is root."""
        return self.bad in ("no read permission", "read-only directory")


@dataclass(frozen=True)
class Outcome:
    """What a cell did: the bad value it gave (as typed), its exit status, its stderr
    lines, the fixture files it changed and the files it made or changed in its scratch
    directory (besides what the cell put there first)."""

    value: str
    status: int
    stderr: tuple[str, ...]
    changed: tuple[str, ...]
    created: tuple[str, ...]
    roots: tuple[str, str]  # the fixtures' directory and the scratch directory it used


def subcommands(parser: argparse.ArgumentParser | None = None
                ) -> dict[str, argparse.ArgumentParser]:
    parser = parser or build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def flag(action: argparse.Action) -> str:
    """How a cell names an argument: its long flag, else its metavar."""
    longs = [s for s in action.option_strings if s.startswith("--")]
    return longs[0] if longs else (action.metavar or action.dest)


def _arguments(p: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in p._actions if not isinstance(a, argparse._HelpAction)]


def numeric_field(name: str) -> bool:
    return FIELD_TYPES.get(name) in ("int", "float")


def cells() -> list[Cell]:
    """Every cell of the matrix, in the parser's order."""
    out: list[Cell] = []
    for command, p in subcommands().items():
        for action in _arguments(p):
            if isinstance(action.type, PathArg):
                bads = INPUTS if action.type.role == "input" else OUTPUTS
                group = action.type.role
                out += [Cell(command, flag(action), bad, group) for bad in bads]
            elif action.type in NUMERIC_TYPES:
                out += [Cell(command, flag(action), bad, "number") for bad in NUMBERS]
                if action.dest == "threads":
                    out += [Cell(command, flag(action), bad, "threads")
                            for bad in ("cores + 1", "999")]
    for name in FIELD_TYPES:
        bads = NUMBERS if numeric_field(name) else ("wrong type",)
        out += [Cell("sweep", name, bad, "spec") for bad in bads]
    out += [Cell("sweep", "SPEC.toml", "not TOML", "spec")]
    return out


# ------------------------------------------------------------------------- fixtures


@dataclass(frozen=True)
class Fixtures:
    """Valid and bad inputs, made once, under ``root`` (which no cell may change)."""

    root: Path

    @property
    def run(self) -> Path:
        return self.root / "run"

    @property
    def checkpoint(self) -> Path:
        return self.run / "checkpoint.pt"

    @property
    def record(self) -> Path:
        return self.root / "record.npz"

    @property
    def spec(self) -> Path:
        return self.root / "spec.toml"


def make_fixtures(root: Path) -> Fixtures:
    """Train the one tiny run every cell reads, record its episodes, write the bad files."""
    from protocolscope import TrainConfig, load_checkpoint, sample_episodes, train

    fx = Fixtures(root)
    train(TrainConfig(game=GAME, hidden=4, epochs=2, eval_every=1, eval_episodes=4,
                      batch_size=4), fx.run, quiet=True, snapshot_every=1)  # for timeline
    sample_episodes(load_checkpoint(fx.checkpoint), n_episodes=8).save(fx.record)
    fx.spec.write_text(f'[base]\ngame = "{GAME}"\nepochs = 1\nhidden = 4\n')
    bad = root / "bad"
    bad.mkdir()
    data = fx.checkpoint.read_bytes()
    for suffix in (".pt", ".npz", ".toml", ""):
        (bad / f"empty{suffix}").write_bytes(b"")
        (bad / f"truncated{suffix}").write_bytes(data[: len(data) // 3])
        with zipfile.ZipFile(bad / f"foreign{suffix}", "w") as z:
            z.writestr("hello.txt", "not ours")
        with open(bad / f"wrongkeys{suffix}", "wb") as fh:
            np.savez(fh, foo=np.zeros(3))
        _newer_record(fx.record, bad / f"newer{suffix}")
        (bad / f"adir{suffix}").mkdir()
        (bad / f"afile{suffix}").write_text("a file\n")
    return fx


def _newer_record(record: Path, out: Path) -> None:
    """``record`` with its header's schema version raised to 99."""
    with np.load(record, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(str(arrays["header"]))
    arrays["header"] = np.array(json.dumps({**header, "format_version": 99}))
    with open(out, "wb") as fh:
        np.savez(fh, **arrays)


_BAD_FILES = {"empty file": "empty", "truncated checkpoint": "truncated",
              "zip not ours": "foreign", "npz wrong keys": "wrongkeys",
              "npz newer schema": "newer", "directory for a file": "adir",
              "file for a directory": "afile"}
_SUFFIX = {"checkpoint": ".pt", "run": ".npz", "spec": ".toml", "mnist": ""}


def _valid_input(holds: str, fx: Fixtures) -> str:
    return str({"checkpoint": fx.checkpoint, "run": fx.run, "spec": fx.spec,
                "mnist": fx.root / "bad" / "adir"}[holds])


def _output_path(action: argparse.Action, scratch: Path) -> Path:
    """A fresh output path for ``action``, with the suffix its metavar asks for."""
    holds = action.type.holds
    if holds != "file":
        return scratch / "out"
    suffix = Path(action.metavar or "").suffix or ".json"
    return scratch / f"out{suffix}"


def _game_for(dest: str) -> str:
    """The game a ``train`` cell of ``dest`` uses: the first that has that option."""
    for name, cls in GAMES.items():
        if any(spec.name == dest for spec in cls.options):
            return name
    return GAME


def _base(p: argparse.ArgumentParser, fx: Fixtures, scratch: Path, game: str
          ) -> dict[argparse.Action, list[str]]:
    """A valid and cheap command line, argument by argument (flags included)."""
    values: dict[argparse.Action, list[str]] = {}
    for action in _arguments(p):
        if isinstance(action.type, PathArg) and action.type.role == "input":
            if action.required or (not action.option_strings and action.nargs != "*"):
                values[action] = [_valid_input(action.type.holds, fx)]
        elif isinstance(action.type, PathArg) and (action.required or action.default):
            values[action] = [str(_output_path(action, scratch))]  # never the default
        elif action.dest in ("game", "games") and not action.option_strings:
            values[action] = [game]
        elif action.dest in CHEAP and action.option_strings:
            values[action] = [CHEAP[action.dest]]
        elif action.dest in CHEAP_FLAGS and action.nargs == 0:
            values[action] = []
    return values


def argv_for(cell: Cell, fx: Fixtures, scratch: Path) -> tuple[list[str], str]:
    """The command line of ``cell`` and its bad value; prepares what it needs under
    ``scratch``."""
    if cell.group == "spec":
        spec = scratch / "spec.toml"
        spec.write_text(_spec_text(cell))
        if cell.bad == "not TOML":
            value = str(spec)
        elif cell.bad == "wrong type":
            value = _wrong_type(cell.arg).strip('"')
        else:
            value = cell.bad
        return ["sweep", str(spec), "--out", str(scratch / "out"), "--dry-run"], value
    p = subcommands()[cell.command]
    (action,) = [a for a in _arguments(p) if flag(a) == cell.arg]
    game = _game_for(action.dest)  # the game a game option needs, else the cheapest
    values = _base(p, fx, scratch, game)
    if cell.group == "input":
        values[action] = [_bad_input(cell.bad, action.type.holds, fx, scratch)]
    elif cell.group == "output":
        values[action] = [_bad_output(cell.bad, action, fx, scratch)]
    elif cell.group == "threads":
        values[action] = [str(machine_cores() + 1) if cell.bad == "cores + 1" else cell.bad]
    else:
        values[action] = [cell.bad]
    argv = [cell.command]
    for act, vals in values.items():
        if not act.option_strings:
            argv += vals
        elif len(vals) == 1 and vals[0].startswith("-"):  # "--flag=-1": never read as a flag
            argv += [f"{flag(act)}={vals[0]}"]
        else:
            argv += [flag(act), *vals]
    return argv, values[action][0]


def _bad_input(bad: str, holds: str, fx: Fixtures, scratch: Path) -> str:
    suffix = _SUFFIX[holds]
    if bad == "missing":
        return str(fx.root / "bad" / f"missing{suffix}")
    if bad == "no read permission":
        copy = scratch / f"unreadable{suffix}"
        source = Path(_valid_input(holds, fx))
        if source.is_dir():
            shutil.copytree(source, copy)
        else:
            shutil.copy(source, copy)
        copy.chmod(0)
        return str(copy)
    return str(fx.root / "bad" / f"{_BAD_FILES[bad]}{suffix}")


def _bad_output(bad: str, action: argparse.Action, fx: Fixtures, scratch: Path) -> str:
    fresh = _output_path(action, scratch)
    if bad == "already exists":
        if action.type.holds == "file":
            fresh.write_text("an earlier output\n")
        elif action.type.holds == "run":  # an earlier run
            shutil.copytree(fx.run, fresh)
        else:
            fresh.mkdir()
            (fresh / "earlier.txt").write_text("an earlier output\n")
        return str(fresh)
    if bad == "under a file":
        (scratch / "afile").write_text("a file\n")
        return str(scratch / "afile" / fresh.name)
    if bad == "under /proc":
        return f"/proc/{fresh.name}"
    if bad == "300-character name":
        return str(scratch / ("n" * 300 + fresh.suffix))
    readonly = scratch / "readonly"
    readonly.mkdir()
    readonly.chmod(0o555)
    return str(readonly / fresh.name)


def _wrong_type(name: str) -> str:
    """A TOML value of another type than the field's: a number for text, text otherwise."""
    return "5" if FIELD_TYPES[name] == "str" else '"abc"'


def _spec_text(cell: Cell) -> str:
    if cell.bad == "not TOML":
        return "[base\ngame = parity\n"
    fields = {"game": f'"{_game_for(cell.arg)}"', "epochs": "1",
              cell.arg: {"abc": '"abc"', "wrong type": _wrong_type(cell.arg)}.get(
                  cell.bad, cell.bad)}
    return "[base]\n" + "".join(f"{k} = {v}\n" for k, v in fields.items())


# --------------------------------------------------------------------------- running


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``root`` with its size and modification time, every directory.

    A run directory's lock file (``.lock``) is left out: taking the lock, even to refuse,
    leaves it, and it holds nothing (docs/reliability.md, "One process per run directory").
    """
    out = {}
    for path in sorted(root.rglob("*")):
        if path.name == ".lock":
            continue
        with contextlib.suppress(OSError):
            st = path.lstat()
            out[str(path.relative_to(root))] = ((0, 0) if path.is_dir()
                                                else (st.st_size, st.st_mtime_ns))
    return out


@contextlib.contextmanager
def no_benchmark() -> Iterator[None]:
    """``bench`` without the benchmark: its arguments are checked before it, and timing
    runs on a shared machine would measure nothing."""
    import protocolscope.training.bench as bench

    saved = bench.run_bench, bench.format_table
    bench.run_bench = lambda **kw: {"threads": kw.get("threads"), "sections": {}}
    bench.format_table = lambda result: "(benchmark left out)"
    try:
        yield
    finally:
        bench.run_bench, bench.format_table = saved


def run_cell(cell: Cell, fx: Fixtures, scratch: Path) -> Outcome:
    """Run ``cell`` through :func:`protocolscope.cli.main` in this process.

    A cell about mode bits run by root (which ignores them) runs as ``nobody`` instead,
    on a copy of the fixtures that ``nobody`` may read (:func:`as_nobody`).
    """
    if cell.needs_permissions and os.geteuid() == 0:
        with as_nobody(fx) as (fx_copy, scratch_copy, become):
            return _run(cell, fx_copy, scratch_copy, become)
    return _run(cell, fx, scratch, contextlib.nullcontext)


def _run(cell: Cell, fx: Fixtures, scratch: Path, become: Any) -> Outcome:
    scratch.mkdir(parents=True, exist_ok=True)
    argv, value = argv_for(cell, fx, scratch)
    before, scratch_before = snapshot(fx.root), snapshot(scratch)
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out), no_benchmark():
        try:
            with become():
                status = cli.main(argv)
        except SystemExit as stop:  # argparse's own errors
            status = stop.code if isinstance(stop.code, int) else 1
    for path in scratch.rglob("*"):  # let the cleanup remove what a cell made read-only
        with contextlib.suppress(OSError):
            path.chmod(0o755 if path.is_dir() else 0o644)
    after, scratch_after = snapshot(fx.root), snapshot(scratch)
    changed = tuple(k for k in sorted(set(before) | set(after)) if before.get(k) != after.get(k))
    created = tuple(k for k in sorted(set(scratch_before) | set(scratch_after))
                    if scratch_before.get(k) != scratch_after.get(k))
    return Outcome(value=value, status=status, stderr=tuple(err.getvalue().splitlines()),
                   changed=changed, created=created, roots=(str(fx.root), str(scratch)))


#: what a command may import before it reads its input: imported before becoming nobody
NOBODY_IMPORTS = ("html.entities", "matplotlib.figure", "matplotlib.backends.backend_agg",
                  "protocolscope.reports.plot", "protocolscope.sweep",
                  "protocolscope.training.loop", "protocolscope.execution.evaluate",
                  "protocolscope.training.bench", "protocolscope.episodes",
                  "protocolscope.reports.analyze", "protocolscope.reports.html_report",
                  "protocolscope.analysis.compare", "protocolscope.analysis.channel",
                  "protocolscope.reports.runs")


@contextlib.contextmanager
def as_nobody(fx: Fixtures) -> Iterator[tuple[Fixtures, Path, Any]]:
    """A copy of the fixtures and a scratch directory that ``nobody`` may use, and a
    context manager that makes this process ``nobody`` (its effective uid and gid: root
    gets them back after)."""
    import pwd

    nobody = pwd.getpwnam("nobody")
    base = Path(tempfile.mkdtemp(prefix="error-matrix-nobody-"))
    try:
        base.chmod(0o755)
        shutil.copytree(fx.root, base / "fixtures")
        for path in [base / "fixtures", *(base / "fixtures").rglob("*")]:
            path.chmod(0o755 if path.is_dir() else 0o644)
        scratch = base / "scratch"
        scratch.mkdir(mode=0o777)
        scratch.chmod(0o777)

        @contextlib.contextmanager
        def become() -> Iterator[None]:
            for name in NOBODY_IMPORTS:  # nobody may not read the interpreter's own files
                importlib.import_module(name)
            os.setegid(nobody.pw_gid)
            os.seteuid(nobody.pw_uid)
            try:
                yield
            finally:
                os.seteuid(0)
                os.setegid(0)

        yield Fixtures(base / "fixtures"), scratch, become
    finally:
        shutil.rmtree(base, ignore_errors=True)


def value_forms(text: str) -> set[str]:
    """How a message may quote the value ``text``: as typed, or as Python prints it."""
    forms = {text}
    with contextlib.suppress(ValueError):
        number = float(text)
        forms |= {repr(number), f"{number:g}"}
        if math.isfinite(number) and number == int(number):
            forms.add(str(int(number)))
    return forms


def names(cell: Cell) -> set[str]:
    """How a message may name the argument of ``cell``."""
    if cell.group == "spec":
        return {cell.arg}
    p = subcommands()[cell.command]
    (action,) = [a for a in _arguments(p) if flag(a) == cell.arg]
    return {cell.arg, action.dest, *action.option_strings}


def response(outcome: Outcome) -> str:
    """The outcome in one line for docs/reliability.md: paths and core counts made generic."""
    if outcome.status == 0:
        return "accepted (exit 0)"
    line = outcome.stderr[-1] if outcome.stderr else ""
    fixtures, scratch = outcome.roots
    line = line.replace(scratch, "OUT").replace(fixtures, "FIX")
    line = line.replace("n" * 300, "N*300")
    cores = machine_cores()
    line = line.replace(f"--threads {cores + 1} ", "--threads CORES+1 ")
    line = line.replace(f"the {cores} cores", "the CORES cores")
    line = line.replace(f"--threads {cores};", "--threads CORES;")
    line = line.removeprefix("protocolscope: error: ")
    return f"exit {outcome.status}: {line}"


def bad_label(cell: Cell) -> str:
    return {"cores + 1": "CORES+1"}.get(cell.bad, cell.bad)


def table(rows: list[tuple[Cell, str]]) -> str:
    """The Markdown table of docs/reliability.md's generated section."""
    lines = ["| command | argument | bad value | response |", "|---|---|---|---|"]
    for cell, text in rows:
        text = text.replace("|", "\\|")
        lines.append(f"| {cell.command} | `{cell.arg}` | {bad_label(cell)} | {text} |")
    return "\n".join(lines) + "\n"


BEGIN = "<!-- error matrix: begin (analysis/tools/error_matrix_table.py writes this part) -->"
END = "<!-- error matrix: end -->"


def committed_table(doc: Path) -> str:
    text = doc.read_text()
    start, end = text.index(BEGIN) + len(BEGIN) + 1, text.index(END)
    return text[start:end]


def write_table(doc: Path, new: str) -> None:
    from protocolscope.runs.storage import atomic_write_text

    text = doc.read_text()
    start, end = text.index(BEGIN) + len(BEGIN) + 1, text.index(END)
    atomic_write_text(doc, text[:start] + new + text[end:])
