"""Sweep specs: a small TOML file whose runs are the product of a grid over a base.

A spec (docs/sweeps.md) has a ``[base]`` table of :class:`TrainConfig` fields and a
``[grid]`` table of lists; the sweep is the Cartesian product of the grid over the
base, less the runs an ``[[exclude]]`` table matches, plus the runs of each
``[[include]]`` table.  Every run gets a deterministic directory under the sweep
directory, named by its grid values (or the spec's ``name`` template).  An optional
``[slurm]`` table holds the Slurm backend's options
(:class:`~protocolscope.sweep.slurm_options.SlurmOptions`).
"""

from __future__ import annotations

import itertools
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocolscope.config import TrainConfig, config_fields, format_value
from protocolscope.errors import ProtocolscopeError, require

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

SPEC_KEYS = ("name", "description", "base", "grid", "exclude", "include", "slurm")
#: TrainConfig field -> its TOML type ("int", "float", "str", "bool" or "dict", a table
#: such as ``game_params = {n_objects = 8}``; None is never given)
FIELD_TYPES = {f.name: str(f.type).split(" | ")[0].split("[")[0] for f in config_fields()}
FIELD_DEFAULTS = {f.name: f.default for f in config_fields()}
# ``preset`` is no field but a spec key: TrainConfig.from_dict applies it, fields win
FIELD_TYPES["preset"], FIELD_DEFAULTS["preset"] = "str", None
_UNSAFE = re.compile(r"[^A-Za-z0-9._,=+-]")
_KINDS = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false",
          "dict": "a table"}


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its directory name, its grid values and its config."""

    name: str
    values: dict[str, Any]
    config: TrainConfig


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated spec: ``keys`` are the grid (and include) keys, in file order;
    ``slurm`` the ``[slurm]`` table as given (checked by the Slurm backend's options)."""

    source: str
    keys: tuple[str, ...]
    runs: tuple[SweepRun, ...]
    text: str = ""
    slurm: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------- the spec


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate the TOML spec at ``path`` (every run's config is built)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ProtocolscopeError(f"cannot read sweep spec {path}: {err.strerror}") from None
    except UnicodeDecodeError:
        raise ProtocolscopeError(f"{path}: not a valid TOML file (not UTF-8 text)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ProtocolscopeError(f"{path}: not a valid TOML file: {err}") from None
    require(data, f"{path}: the sweep spec is empty (docs/sweeps.md gives its tables)")
    return parse_spec(data, source=str(path), text=text)


def _check_keys(table: dict[str, Any], source: str, where: str) -> None:
    for key in table:
        require(key in FIELD_TYPES,
                f"{source}: unknown key {key!r} in {where} (not a TrainConfig field)")


def _coerce(key: str, value: Any, source: str, where: str) -> Any:
    kind = FIELD_TYPES[key]
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = {"bool": isinstance(value, bool), "str": isinstance(value, str),
          "int": number and isinstance(value, int), "float": number,
          "dict": isinstance(value, dict)}[kind]
    require(ok, f"{source}: {where} {key} must be {_KINDS[kind]}, got {value!r}")
    # TOML has nan and inf literals; no field means anything by them (an exclude with nan
    # would also match nothing, since nan != nan)
    require(kind != "float" or math.isfinite(value),
            f"{source}: {where} {key} must be a finite number, got {value!r}")
    return float(value) if kind == "float" else value


def _table(data: dict[str, Any], key: str, source: str) -> dict[str, Any]:
    table = data.get(key, {})
    require(isinstance(table, dict), f"{source}: {key} must be a table ([{key}])")
    _check_keys(table, source, f"[{key}]")
    return table


def _tables(data: dict[str, Any], key: str, source: str) -> list[dict[str, Any]]:
    tables = data.get(key, [])
    require(isinstance(tables, list) and all(isinstance(t, dict) for t in tables),
            f"{source}: {key} must be an array of tables ([[{key}]])")
    for i, table in enumerate(tables, 1):
        _check_keys(table, source, f"[[{key}]] #{i}")
        require(table, f"{source}: [[{key}]] #{i} is empty")
    return tables


def _choices(table: dict[str, Any], source: str, where: str,
             lists_only: bool = False) -> dict[str, list[Any]]:
    """{key: [values]} of a grid-like table; a scalar stands for a one-value list."""
    out = {}
    for key, value in table.items():
        if lists_only:
            require(isinstance(value, list) and value,
                    f"{source}: {where} {key} must be a non-empty list, got {value!r}")
        values = value if isinstance(value, list) else [value]
        require(values, f"{source}: {where} {key} is an empty list")
        out[key] = [_coerce(key, v, source, where) for v in values]
    return out


def _product(choices: dict[str, list[Any]]) -> list[dict[str, Any]]:
    keys = list(choices)
    return [dict(zip(keys, combo, strict=True))
            for combo in itertools.product(*(choices[k] for k in keys))]


def parse_spec(data: dict[str, Any], source: str = "<spec>", text: str = "") -> SweepSpec:
    """Validate a spec already read from TOML; see the module docstring and docs/sweeps.md."""
    for key in data:
        require(key in SPEC_KEYS,
                f"{source}: unknown key {key!r} (a sweep spec has {', '.join(SPEC_KEYS)})")
    template = data.get("name")
    require(template is None or isinstance(template, str),
            f"{source}: name must be a string template such as \"{{method}}_s{{seed}}\"")
    require(isinstance(data.get("description", ""), str), f"{source}: description must be text")
    base = {k: _coerce(k, v, source, "[base]") for k, v in _table(data, "base", source).items()}
    grid = _choices(_table(data, "grid", source), source, "[grid]", lists_only=True)
    excludes = [_choices(t, source, f"[[exclude]] #{i}")
                for i, t in enumerate(_tables(data, "exclude", source), 1)]
    includes = [_choices(t, source, f"[[include]] #{i}")
                for i, t in enumerate(_tables(data, "include", source), 1)]

    keys = list(grid)
    for inc in includes:
        keys += [k for k in inc if k not in keys]
    defaults = {**FIELD_DEFAULTS, **base}
    points = _product(grid)
    for i, exc in enumerate(excludes, 1):
        kept = [p for p in points
                if not all({**defaults, **p}[k] in vals for k, vals in exc.items())]
        require(len(kept) < len(points), f"{source}: [[exclude]] #{i} matches no run")
        points = kept
    for inc in includes:
        points += _product(inc)
    require(points, f"{source}: the sweep has no runs")

    runs, seen = [], {}
    for point in points:
        effective = {**defaults, **point}
        try:
            config = TrainConfig.from_dict({**base, **point})
        except ProtocolscopeError as err:  # a spec of one run is its [base]: no "run run"
            if not point:
                raise ProtocolscopeError(f"{source}: [base] {err}") from None
            name = _run_name(template, {k: effective[k] for k in keys}, effective, source)
            raise ProtocolscopeError(f"{source}: run {name!r}: {err}") from None
        resolved = {**config.to_dict(), "preset": effective["preset"]}  # sigma resolved
        values = {k: resolved[k] for k in keys}
        name = _run_name(template, values, resolved, source)
        require(name not in seen,
                f"{source}: two runs share the directory name {name!r} "
                f"({seen.get(name)} and {values}); give them a distinct `name` template")
        seen[name] = values
        runs.append(SweepRun(name=name, values=values, config=config))
    slurm = data.get("slurm", {})
    require(isinstance(slurm, dict), f"{source}: slurm must be a table ([slurm])")
    if slurm:
        from protocolscope.sweep.slurm_options import SlurmOptions

        SlurmOptions.from_table(slurm, source)  # checked now, used by --backend slurm
    return SweepSpec(source=source, keys=tuple(keys), runs=tuple(runs), text=text,
                     slurm=dict(slurm))


def _run_name(template: str | None, values: dict[str, Any], effective: dict[str, Any],
              source: str) -> str:
    if template is None:
        raw = ",".join(f"{k}={format_value(v)}" for k, v in values.items()) or "run"
    else:
        try:
            raw = template.format_map(effective)
        except KeyError as err:
            raise ProtocolscopeError(
                f"{source}: name template {template!r}: unknown field {err.args[0]!r}"
            ) from None
        except (ValueError, IndexError, AttributeError) as err:
            raise ProtocolscopeError(f"{source}: name template {template!r}: {err}") from None
    name = _UNSAFE.sub("_", raw)
    require(name.strip(".") != "", f"{source}: name template {template!r} gives {name!r}")
    require(len(name) <= 200, f"{source}: run directory name {name[:40]}... is over "
                              "200 characters; set a shorter `name` template")
    return name
