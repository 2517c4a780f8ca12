"""Shared helpers of the analysis scripts: reading the committed learning curves."""

from __future__ import annotations

import csv
import re
import sys
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
FIGURES = HERE / "figures"
TRAINED = HERE.parent / "trained"
_NAME = re.compile(r"^(?P<config>.+)_s(?P<seed>\d+)$")


def cpu_name() -> str:
    """The CPU's model name as ``lscpu`` gives it, for the benchmarks' first line."""
    import subprocess

    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    except OSError:
        return "unknown CPU"
    return next((line.split(":", 1)[1].strip() for line in text.splitlines()
                 if line.startswith("Model name")), "unknown CPU")


@contextmanager
def base_worktree(revision: str, tmp: str | Path) -> Iterator[Path]:
    """``revision`` checked out into ``tmp/base`` (a git worktree of this repository) for
    the ``with`` block, removed after: what a benchmark against another revision runs."""
    import subprocess

    base = Path(tmp) / "base"
    subprocess.run(["git", "-C", str(HERE.parent), "worktree", "add", "-q", "--detach",
                    str(base), revision], check=True)
    try:
        yield base
    finally:
        subprocess.run(["git", "-C", str(HERE.parent), "worktree", "remove", "--force",
                        str(base)], check=False)


def config_and_seed(name: str) -> tuple[str, int] | None:
    """``"switch3_dial_s2"`` -> ``("switch3_dial", 2)``: how runs and curves are named."""
    match = _NAME.match(name)
    return (match["config"], int(match["seed"])) if match else None


def read_curve(path: Path) -> dict[str, np.ndarray]:
    """A CSV's columns as arrays: a run's ``metrics.csv`` (or a copy under results/)
    through :func:`protocolscope.runs.rundir.read_curve`, any other table as it is."""
    from protocolscope.runs.rundir import REQUIRED_METRICS
    from protocolscope.runs.rundir import read_curve as read_metrics_curve

    with open(path, encoding="utf-8") as fh:
        header = next(csv.reader(fh), [])
    if set(REQUIRED_METRICS) <= set(header):
        return read_metrics_curve(path)
    with open(path, encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in header} if rows else {}


def load_results(prefix: str = "") -> dict[str, dict[int, dict[str, np.ndarray]]]:
    """{config name: {seed: curve}} for every ``results/<config>_s<seed>.csv`` that holds
    at least one evaluation (a run collected before its first one has only a header)."""
    out: dict[str, dict[int, dict[str, np.ndarray]]] = defaultdict(dict)
    for path in sorted(RESULTS.glob(f"{prefix}*.csv")):
        named = config_and_seed(path.stem)
        if named:
            curve = read_curve(path)
            if len(curve.get("epoch", ())):
                out[named[0]][named[1]] = curve
    return dict(out)


def first_epoch_reaching(curve: dict[str, np.ndarray], level: float) -> float:
    hit = np.nonzero(curve["test_normalised"] >= level)[0]
    return float(curve["epoch"][hit[0]]) if len(hit) else float("nan")


def truncate(curve: dict[str, np.ndarray], epoch: float) -> dict[str, np.ndarray]:
    """The part of a learning curve up to and including ``epoch``."""
    keep = curve["epoch"] <= epoch
    return {k: v[keep] for k, v in curve.items()}


def common_budget(seeds: dict[int, dict[str, np.ndarray]]) -> float:
    """The last epoch that every seed reached (seeds may have been trained for longer)."""
    return float(min(c["epoch"][-1] for c in seeds.values()))


def longer_seeds(seeds: dict[int, dict[str, np.ndarray]]) -> dict[int, dict[str, np.ndarray]]:
    """The seeds that were trained past the common budget (resumed for longer)."""
    budget = common_budget(seeds)
    return {k: c for k, c in seeds.items() if c["epoch"][-1] > budget}


def summarise(seeds: dict[int, dict[str, np.ndarray]], last: int = 5) -> dict[str, float]:
    """Final normalised reward (mean of the last ``last`` evaluations) over seeds, and more.

    Every seed is cut at the common budget (the last epoch all seeds reached), so a seed
    that was resumed for longer is compared at the same epoch as the others.
    """
    budget = common_budget(seeds)
    curves = [truncate(c, budget) for c in seeds.values()]
    finals = np.array([c["test_normalised"][-last:].mean() for c in curves])
    return {
        "seeds": len(curves),
        "epochs": budget,
        "finals": finals,
        "final_mean": float(finals.mean()),
        "final_std": sample_std(finals),
        "solved_fraction": float(np.mean(finals >= 0.95)),
        **{key: value for level in (0.9, 0.95) for key, value in _reaching(curves, level).items()},
        "wall_s_mean": float(np.mean([c["wall_s"][-1] for c in curves])),
        "trend": float(np.mean([trend(c) for c in curves])),
    }


def sample_std(values: np.ndarray) -> float:
    """The sample standard deviation (ddof = 1) over seeds; nan for a single seed."""
    values = np.asarray(values, dtype=float)
    return float(values.std(ddof=1)) if values.size > 1 else float("nan")


def median_epoch(epochs: np.ndarray) -> float:
    """Median of first epochs at a level (nan: never), a seed that never got there
    counting as later than any; nan when half or more never did."""
    median = float(np.median(np.where(np.isnan(epochs), np.inf, epochs)))
    return median if np.isfinite(median) else float("nan")


def _reaching(curves: list[dict[str, np.ndarray]], level: float) -> dict[str, float]:
    """:func:`median_epoch` of the seeds' first epochs at ``level``, and how many got there."""
    epochs = np.array([first_epoch_reaching(c, level) for c in curves])
    return {f"epochs_to_{level}": median_epoch(epochs),
            f"seeds_to_{level}": float((~np.isnan(epochs)).sum())}


def trend(curve: dict[str, np.ndarray], fraction: float = 0.2) -> float:
    """Is the curve still moving?  Mean test reward over the last ``fraction`` of the
    epochs minus its mean over the ``fraction`` before (near 0: flattened)."""
    epoch, value = curve["epoch"], curve["test_normalised"]
    last = epoch[-1]
    window = fraction * last
    recent = value[epoch > last - window]
    before = value[(epoch > last - 2 * window) & (epoch <= last - window)]
    return float(recent.mean() - before.mean()) if len(recent) and len(before) else float("nan")


def plot_band(ax, seeds: dict[int, dict[str, np.ndarray]], label: str, **style) -> None:
    """Mean +- sample std over seeds of the test normalised reward, up to the common budget;
    where only some seeds were trained longer, their mean goes on as a thin line."""
    budget = common_budget(seeds)
    curves = [truncate(c, budget) for c in seeds.values()]
    n = min(len(c["epoch"]) for c in curves)
    epochs = curves[0]["epoch"][:n]
    values = np.stack([c["test_normalised"][:n] for c in curves])
    mean = values.mean(0)
    std = values.std(0, ddof=1) if len(values) > 1 else np.zeros_like(mean)
    (line,) = ax.plot(epochs, mean, label=f"{label} ({len(seeds)} seeds)", **style)
    ax.fill_between(epochs, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    longer = longer_seeds(seeds)
    if longer:
        ext = [truncate(c, common_budget(longer)) for c in longer.values()]
        start, k = n - 1, min(len(c["epoch"]) for c in ext)
        ax.plot(ext[0]["epoch"][start:k],
                np.mean([c["test_normalised"][start:k] for c in ext], axis=0),
                color=line.get_color(), lw=0.8, alpha=0.7, linestyle=style.get("linestyle", "-"))


def _figure_parser(description: str):
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--out", type=Path, default=FIGURES, help="where to write the PNGs")
    parser.add_argument("--allow-missing", action="store_true",
                        help="skip an output whose input is missing (saying which) instead "
                             "of failing")
    return parser


def need(args, output: str, present: bool, what: str) -> bool:
    """Whether to write ``output`` (one of the script's ``OUTPUTS``): True when its input
    ``what`` is ``present``.  Otherwise, with ``--allow-missing``, one line saying that
    it is skipped and False; without it, one line ``SCRIPT: error: ...`` and exit status 2."""
    if present:
        return True
    script = Path(sys.argv[0]).stem
    if getattr(args, "allow_missing", False):
        print(f"{script}: skipped {output}: no {what}", file=sys.stderr)
        return False
    print(f"{script}: error: no {what} for {output} (--allow-missing skips it)",
          file=sys.stderr)
    raise SystemExit(2)


def figure_args(description: str):
    """Parse the one option every figure script has: ``--out DIR`` (default figures/)."""
    args = _figure_parser(description).parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def evaluate_args(description: str, evaluate_help: str, episodes: int):
    """``--out DIR`` plus ``--evaluate DIR`` (measure run directories first) and
    ``--episodes N``: the options of the scripts that also evaluate checkpoints."""
    parser = _figure_parser(description)
    parser.add_argument("--evaluate", type=Path, metavar="DIR", help=evaluate_help)
    parser.add_argument("--episodes", type=int, default=episodes,
                        help=f"greedy episodes per measurement (with --evaluate; "
                             f"default {episodes})")
    args = parser.parse_args()
    if args.evaluate is not None and not args.evaluate.is_dir():
        parser.error(f"--evaluate: {args.evaluate} is not a directory")
    if args.episodes < 1:
        parser.error(f"--episodes must be positive, got {args.episodes}")
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def new_figure(ncols: int = 1, width: float = 5.0, height: float = 3.6):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), layout="constrained")
    return fig, fig.subplots(1, ncols, squeeze=False)[0]


METHOD_STYLE = {
    "dial": dict(label="DIAL", color="C0"),
    "dialns": dict(label="DIAL-NS", color="C0", linestyle="--"),
    "rial": dict(label="RIAL", color="C1"),
    "rialns": dict(label="RIAL-NS", color="C1", linestyle="--"),
    "nocomm": dict(label="NoComm", color="C2"),
    "dialnscopy": dict(label="DIAL-NS, agents start identical", color="C4", linestyle=":"),
    "rialnscopy": dict(label="RIAL-NS, agents start identical", color="C3", linestyle=":"),
    # Fig. 3b at the paper's 50,000 epochs (populations, analysis/sweeps/fig3b_switch4_50k.toml)
    "dial50k": dict(label="DIAL, 50k epochs", color="C9"),
    "rial50k": dict(label="RIAL, 50k epochs", color="C6"),
}


def plot_methods(ax, prefix: str, title: str) -> list[str]:
    """Bands for ``<prefix>_<method>`` of every method with results; returns those drawn
    (the figure's input is missing when none is)."""
    results = load_results(prefix + "_")
    drawn = []
    for method, style in METHOD_STYLE.items():
        seeds = results.get(f"{prefix}_{method}")
        if seeds:
            style = dict(style)
            plot_band(ax, seeds, style.pop("label"), **style)
            drawn.append(method)
    ax.set_title(title)
    ax.set_xlabel("epoch (batches of 32 episodes)")
    ax.set_ylabel("test reward / oracle")
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    if drawn:
        ax.legend(fontsize=8)
    return drawn


def trained(name: str):
    """The checkpoint ``trained/<name>``, or None when it has not been exported."""
    from protocolscope import load_checkpoint
    from protocolscope.runs.rundir import CHECKPOINT_FILE

    path = TRAINED / name / CHECKPOINT_FILE
    return load_checkpoint(path) if path.exists() else None


def write_rows(path: Path, fields: tuple[str, ...], rows: list[dict]) -> None:
    """A results CSV: the ``fields`` of each row, floats to four decimals."""
    with open(path, "w", encoding="utf-8", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: f"{row[k]:.4f}" if isinstance(row[k], float) else row[k]
                             for k in fields})


def evaluate_into(script: str, evaluate, args, path: Path, fields: tuple[str, ...]) -> bool:
    """With ``--evaluate DIR``: ``evaluate(DIR, episodes)`` written to the CSV ``path``.

    False (after one line on stderr; the scripts then exit 2) when it raises a
    protocolscope error, such as a foreign checkpoint; True otherwise, and when there
    is nothing to evaluate.
    """
    from protocolscope.errors import ProtocolscopeError

    if args.evaluate is None:
        return True
    try:
        rows = evaluate(args.evaluate, args.episodes)
    except ProtocolscopeError as err:
        print(f"{script}: error: {err}", file=sys.stderr)
        return False
    write_rows(path, fields, rows)
    print(f"wrote {path} ({len(rows)} rows)")
    return True
