"""A report a person opens: one self-contained HTML page of a run, a sweep or a record.

:func:`write_report` (``protocolscope report PATH --out report.html``) reads

* an episodes record (``.npz``, from ``protocolscope sample`` or from any trainer, see
  :meth:`~protocolscope.episodes.Episodes.from_arrays`);
* a run directory (``metrics.csv``, ``config.json``, ``checkpoint.pt``, maybe
  ``snapshots/``): its checkpoint is sampled greedily;
* a sweep directory (run directories in it);
* or an output directory of ``protocolscope analyze`` (``episodes.npz``, ``metrics.json``,
  ``protocol.txt`` and its figures), which ``analyze`` itself turns into ``report.html``;

and writes one HTML file: the learning curve(s), the protocol (the game's own view from
:func:`protocolscope.reports.analyze.protocol_summary` where there is one, and the generic
message-by-feature table of :func:`~protocolscope.analysis.message_table.message_table`),
the metrics of :func:`~protocolscope.analysis.metrics.protocol_metrics` with their
baselines, the channel (the DRU density at the run's sigma and the message activations),
the snapshot timeline when the run has snapshots and, for a sweep, a table of the runs with
the protocol each formed (:func:`~protocolscope.analysis.compare.cluster_protocols`).

The page needs nothing else: figures are PNGs embedded as base64 ``data:`` URIs, the
style sheet is inline, there is no script and no link to the network.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocolscope.algorithms import ALGORITHMS, get_channel
from protocolscope.episodes import Episodes
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.execution.play import load_episodes
from protocolscope.runs.rundir import CHECKPOINT_FILE, METRICS_FILE, is_run, read_config
from protocolscope.runs.storage import atomic_write_text, check_writable

KINDS = ("record", "run", "sweep", "analysis")
#: the figures' resolution in the page
DPI = 90
_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em;
       margin-top: 2em; } h3 { font-size: 1.05em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .9em; display: block;
        max-width: 100%; overflow-x: auto; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #f3f3f3; } td.l, th.l { text-align: left; }
pre { background: #f7f7f7; padding: .8em; overflow-x: auto; font-size: .85em; }
img { max-width: 100%; height: auto; display: block; margin: .6em 0; }
.note { color: #666; font-size: .9em; } nav li { margin: .1em 0; }
"""


# ---------------------------------------------------------------------------------------------
# HTML pieces
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Section:
    """One ``<section>`` of the page: a title and its HTML body."""

    title: str
    body: str

    @property
    def anchor(self) -> str:
        return "".join(c if c.isalnum() else "-" for c in self.title.lower()).strip("-")


@dataclass(frozen=True)
class Report:
    """A rendered report (the result of :func:`build_report`).

    Attributes
    ----------
    html : str
        The page.
    kind : str
        ``"record"``, ``"run"``, ``"sweep"`` or ``"analysis"``.
    title : str
    sections : tuple of str
        The section titles.
    n_images : int
        Embedded figures.
    """

    html: str
    kind: str
    title: str
    sections: tuple[str, ...]
    n_images: int


def esc(text: Any) -> str:
    """HTML-escaped ``str(text)``."""
    return html.escape(str(text), quote=True)


def png_bytes(fig: Any, dpi: int = DPI) -> bytes:
    """A matplotlib figure rendered to PNG bytes (Agg, no pyplot)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def img(png: bytes, alt: str) -> str:
    """An ``<img>`` whose source is the PNG itself, as a base64 ``data:`` URI."""
    require(png[:8] == b"\x89PNG\r\n\x1a\n", f"figure {alt!r} is not a PNG")
    data = base64.b64encode(png).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{esc(alt)}">'


def figure(fig: Any, alt: str) -> str:
    """An embedded figure."""
    return img(png_bytes(fig), alt)


def fmt(value: Any, digits: int = 3) -> str:
    """A number for a table: ``digits`` decimals, "-" for NaN or None."""
    if value is None:
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "-" if not math.isfinite(float(value)) else f"{float(value):.{digits}f}"
    return str(value)


def table(header: Sequence[str], rows: Iterable[Sequence[Any]], left: int = 1) -> str:
    """An HTML table; the first ``left`` columns are left-aligned text."""
    def cell(tag: str, i: int, v: Any) -> str:
        cls = ' class="l"' if i < left else ""
        return f"<{tag}{cls}>{esc(fmt(v))}</{tag}>"

    head = "".join(cell("th", i, h) for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(cell("td", i, v) for i, v in enumerate(r)) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def note(text: str) -> str:
    return f'<p class="note">{esc(text)}</p>'


def pre(text: str) -> str:
    return f"<pre>{esc(text)}</pre>"


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def text_html(text: str) -> str:
    """A protocol view's text as a page reads it: each run of two or more lines of the same
    number (two or more) of space-separated columns, all but the first mostly numbers, is
    an HTML table (the first line its header); a decision tree (``|---``) stays
    preformatted; other lines are paragraphs."""
    out: list[str] = []
    prose: list[str] = []

    def flush() -> None:
        if prose:
            out.append(pre("\n".join(prose)) if any("|---" in line for line in prose)
                       else "<p>" + "<br>".join(esc(line) for line in prose) + "</p>")
            prose.clear()

    for block in re.split(r"\n\s*\n", text.strip("\n")):
        lines, i = block.splitlines(), 0
        while i < len(lines):
            width, j = len(lines[i].split()), i + 1
            while (width >= 2 and j < len(lines) and "|" not in lines[j]
                   and len(lines[j].split()) == width):
                j += 1
            body = [line.split() for line in lines[i + 1:j]]
            if "|" not in lines[i] and body and all(
                    sum(map(_is_number, row)) * 2 >= len(row) for row in body):
                flush()
                out.append(table(lines[i].split(), body))
                i = j
            else:
                prose.append(lines[i])
                i += 1
        flush()
    return "".join(out)


def render_page(title: str, sections: Sequence[Section], subtitle: str = "") -> str:
    """The whole page: inline style, a table of contents, the sections; no script."""
    from protocolscope.version import __version__

    toc = "".join(f'<li><a href="#{s.anchor}">{esc(s.title)}</a></li>' for s in sections)
    body = "".join(f'<section id="{s.anchor}"><h2>{esc(s.title)}</h2>{s.body}</section>'
                   for s in sections)
    sub = f"<p>{esc(subtitle)}</p>" if subtitle else ""
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{_STYLE}</style></head><body>"
            f"<h1>{esc(title)}</h1>{sub}<nav><ul>{toc}</ul></nav>{body}"
            f'<p class="note">protocolscope {esc(__version__)}; '
            "figures are embedded, nothing is loaded from elsewhere.</p></body></html>\n")


# ---------------------------------------------------------------------------------------------
# sections
# ---------------------------------------------------------------------------------------------


def _curve_figure(curves: dict[str, dict[str, np.ndarray]]) -> Any:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 3.6), layout="constrained")
    ax = fig.add_subplot()
    for name, curve in curves.items():
        (line,) = ax.plot(curve["epoch"], curve["test_normalised"], label=f"{name} test")
        if "train_reward" in curve and "test_reward" in curve:
            # metrics.csv normalises only the test column: its ratio gives the oracle
            ok = np.abs(curve["test_normalised"]) > 1e-9
            oracle = (float(np.median(curve["test_reward"][ok] / curve["test_normalised"][ok]))
                      if ok.any() else 1.0)
            ax.plot(curve["epoch"], curve["train_reward"] / oracle, color=line.get_color(),
                    alpha=0.4, ls="--", label=f"{name} train (noisy channel, exploring)")
    ax.set(xlabel="epoch", ylabel="reward / oracle")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return fig


def curve_section(curves: dict[str, dict[str, np.ndarray]]) -> Section:
    """The learning curve: test normalised reward (and the training reward) per epoch."""
    if not curves or not any(len(c.get("epoch", ())) for c in curves.values()):
        return Section("Learning curve", note("No learning curve: a record holds episodes, "
                                              "not the training that produced them."))
    rows = []
    for name, c in curves.items():
        best = int(np.argmax(c["test_normalised"]))
        rows.append((name, int(c["epoch"][-1]), c["test_normalised"][-1],
                     c["test_normalised"][best], int(c["epoch"][best])))
    return Section("Learning curve", figure(_curve_figure(curves), "learning curve") + table(
        ("run", "epochs", "final test (normalised)", "best", "at epoch"), rows))


def tracked_section(tracked: dict[str, list[float]]) -> Section | None:
    """The protocol metrics tracked during training (``--track-metrics``, in
    ``metrics.csv``): each against the epoch, beside its shuffled baseline; None without."""
    from matplotlib.figure import Figure

    keys = [k for k in tracked if k != "epoch" and not k.endswith(":baseline")]
    if not keys:
        return None
    epochs = np.asarray(tracked["epoch"])
    fig = Figure(figsize=(7, 3.6), layout="constrained")
    ax = fig.add_subplot()
    rows = []
    for key in keys:
        values = np.asarray(tracked[key], dtype=np.float64)
        (line,) = ax.plot(epochs, values, marker=".", label=key)
        base = tracked.get(f"{key}:baseline")
        if base is not None:
            ax.plot(epochs, base, color=line.get_color(), ls=":", alpha=0.7)
        ok = np.isfinite(values)
        rows.append((key, values[ok][-1] if ok.any() else math.nan,
                     np.asarray(base)[ok][-1] if base is not None and ok.any() else math.nan,
                     int(epochs[ok][-1]) if ok.any() else "-"))
    ax.set(xlabel="epoch", ylabel="value (dotted: shuffled baseline)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return Section("Tracked during training", figure(fig, "tracked metrics") + table(
        ("metric", "last value", "its baseline", "at epoch"), rows))


def protocol_section(episodes: Episodes, max_senders: int = 4) -> Section:
    """The game's own protocol view (where there is one) and the generic message table."""
    from protocolscope.analysis.message_table import message_table, most_informative_feature
    from protocolscope.analysis.metrics import heard_mask

    parts = []
    try:
        from protocolscope.reports.analyze import protocol_summary

        text, _, figures = protocol_summary(episodes)
        parts.append("<h3>The game's own view</h3>" + text_html(text))
        parts += [figure(fig, name) for name, fig in figures.items()]
    except ProtocolscopeError as err:
        parts.append(note(f"No game-specific view ({err})."))
    heard = heard_mask(episodes, refuse_none=False)
    senders = [int(a) for a in np.flatnonzero(heard.any(axis=(0, 1)))]
    who: list[int | None] = senders if 1 < len(senders) <= max_senders else [None]
    parts.append("<h3>Messages by feature</h3>" + note(
        "P(message | feature value) of the heard messages, for the feature each sender's "
        "messages carry most information about (counts in the table)."))
    if not episodes.features:
        parts.append(note("The record has no features: nothing to tabulate the messages by."))
        return Section("Protocol", "".join(parts))
    if not senders:
        parts.append(note("No message is heard in these episodes: nothing to tabulate."))
        return Section("Protocol", "".join(parts))
    for agent in who:
        feature = most_informative_feature(episodes, agent)
        tab = message_table(episodes, feature, agent)
        label = "all senders" if agent is None else f"agent {agent}"
        parts.append(f"<h3>{esc(label)}: messages by {esc(feature)}</h3>")
        parts.append(figure(tab.plot(), f"P(message | {feature}), {label}"))
        rows = [(v, *c.tolist(), int(c.sum())) for v, c in zip(tab.values, tab.counts,
                                                              strict=True)]
        parts.append(table((feature, *tab.words, "total"), rows))
    return Section("Protocol", "".join(parts))


def metrics_section(episodes: Episodes, n_shuffles: int = 20, seed: int = 0,
                    extra: dict[str, Any] | None = None) -> tuple[Section, dict[str, Any]]:
    """The metrics with their baselines, pooled and per sender."""
    from protocolscope.analysis.metrics import heard_mask, protocol_metrics, signalling_information

    pm = protocol_metrics(episodes, n_shuffles=n_shuffles, seed=seed)
    rows = [(name, r.unit, r.value, r.baseline_mean, r.baseline_std, r.excess, r.upper_bound,
             r.n_samples) for name, r in pm.results.items()]
    parts = [note(f"Baselines: the same metric after the messages are permuted across samples, "
                  f"{n_shuffles} times (mean +- sample std). docs/analysis.md defines each "
                  "metric and says what it does not show."),
             table(("metric", "unit", "value", "baseline", "+-", "excess", "at most", "samples"),
                   rows, left=2)]
    if pm.skipped:
        parts.append(table(("not computed", "why"), pm.skipped.items(), left=2))
    heard = heard_mask(episodes, refuse_none=False)
    senders = [int(a) for a in np.flatnonzero(heard.any(axis=(0, 1)))]
    names = sorted(episodes.features)
    if 1 < len(senders) <= 8 and names:
        per = []
        for agent in senders:
            row: list[Any] = [f"agent {agent}"]
            for name in names:
                r = signalling_information(episodes, name, agent, n_shuffles=n_shuffles,
                                           seed=seed)
                row.append(f"{r.value:.3f} ({r.baseline_mean:.3f})")
            per.append(row)
        parts.append("<h3>Signalling information by sender</h3>" + note(
            "Bits each sender's messages carry about each of its features (baseline).")
            + table(("sender", *names), per, left=len(names) + 1))
    if extra:
        parts.append("<h3>From the checkpoint</h3>" + table(
            ("metric", "value"), sorted(extra.items()), left=1))
    return Section("Metrics", "".join(parts)), pm.to_dict()


def channel_section(episodes: Episodes, sigma: float | None, method: str | None) -> Section:
    """The DRU density at the run's sigma and the heard messages' pre-channel values."""
    from protocolscope.analysis.activations import bimodality
    from protocolscope.analysis.metrics import heard_mask

    parts = []
    # a record of another trainer may name a method of its own, with no DRU known of it
    dru = (method is not None and method in ALGORITHMS
           and get_channel(method, episodes.message_length).changes_at_execution)
    if dru and sigma is not None and sigma > 0:
        from protocolscope.analysis.channel import plot_dru_density

        parts.append(figure(plot_dru_density(sigmas=(float(sigma),)), f"DRU sigma={sigma:g}"))
        parts.append(note(f"The training channel: DIAL's discretise/regularise unit at sigma = "
                          f"{sigma:g} (docs/channel.md)."))
    elif dru:
        parts.append(note("DIAL without channel noise (sigma = 0): no DRU density to draw."))
    else:
        parts.append(note(f"No DRU: the messages of method {method or 'unknown'} are discrete."))
    heard = heard_mask(episodes, refuse_none=False)
    raw = np.asarray(episodes.messages_raw, dtype=np.float64)[heard].reshape(-1)
    if raw.size >= 2 and np.unique(raw).size > 2:
        from matplotlib.figure import Figure

        d = bimodality(raw)
        fig = Figure(figsize=(6, 3), layout="constrained")
        ax = fig.add_subplot()
        ax.hist(raw, bins=50, color="tab:blue")
        ax.axvline(0.0, color="grey", ls=":")
        ax.set(xlabel="message before the channel", ylabel="count",
               title=f"heard messages, {raw.size} values; bimodality D = {d:.2f}")
        parts.append(figure(fig, "message activations"))
    else:
        parts.append(note("The heard messages take at most two values before the channel: "
                          "no activation histogram."))
    return Section("Channel", "".join(parts))


def timeline_section(run_dir: Path, n_episodes: int, seed: int) -> Section | None:
    """The snapshot timeline, when the run has snapshots."""
    from protocolscope.reports.runs import snapshot_files, snapshot_timeline

    if not snapshot_files(run_dir):
        return None
    tl = snapshot_timeline(run_dir, n_episodes=n_episodes, seed=seed)
    rows = [(int(e), *(tl.metrics[k][i] for k in ("message_entropy", "signalling", "listening",
                                                   "agreement_with_final",
                                                   "agreement_with_previous")))
            for i, e in enumerate(tl.epochs)]
    return Section("Protocol over training", figure(tl.plot(), "timeline") + pre(tl.to_text())
                   + table(("epoch", "entropy", "signalling", "listening", "kappa final",
                            "kappa previous"), rows))


# ---------------------------------------------------------------------------------------------
# the four kinds of input
# ---------------------------------------------------------------------------------------------


def _is_analysis(path: Path) -> bool:
    return all((path / n).is_file() for n in ("episodes.npz", "metrics.json", "protocol.txt"))


def report_kind(path: str | Path) -> str:
    """Which kind of input ``path`` is (:data:`KINDS`)."""
    path = Path(path)
    require(path.exists(), f"{path}: no such file or directory")
    if path.is_file():
        require(path.suffix == ".npz", f"{path}: a report reads an episodes .npz, a run, "
                                       "a sweep or an analysis directory")
        return "record"
    if _is_analysis(path):
        return "analysis"
    if is_run(path):
        require((path / CHECKPOINT_FILE).is_file(),
                f"{path}: the run has no {CHECKPOINT_FILE} yet")
        return "run"
    runs = [p for p in sorted(path.iterdir()) if p.is_dir() and is_run(p)]
    require(runs, f"{path}: not a run, sweep or analysis directory")
    return "sweep"


def _record_sections(episodes: Episodes, n_shuffles: int, seed: int,
                     extra: dict[str, Any] | None = None) -> list[Section]:
    sigma = episodes.meta.get("sigma")
    return [protocol_section(episodes),
            metrics_section(episodes, n_shuffles, seed, extra)[0],
            channel_section(episodes, sigma, episodes.method)]


def _describe(episodes: Episodes) -> str:
    missing = f"; not recorded: {', '.join(episodes.missing)}" if episodes.missing else ""
    return (f"{episodes.n_episodes} episodes of {episodes.game} ({episodes.method}), "
            f"{episodes.n_steps} steps, {episodes.n_agents} agents, messages of "
            f"{episodes.message_length} symbol(s) from {episodes.vocab_size}; features: "
            f"{', '.join(sorted(episodes.features)) or 'none'}{missing}")


def record_report(path: Path, n_shuffles: int = 20, seed: int = 0) -> tuple[str, list[Section]]:
    episodes = Episodes.load(path)
    sections = [Section("Record", note(_describe(episodes))), curve_section({})]
    return f"Protocol report: {path.name}", sections + _record_sections(episodes, n_shuffles, seed)


def run_report(run: Path, n_episodes: int = 1000, seed: int = 0, n_shuffles: int = 20,
               timeline_episodes: int = 300) -> tuple[str, list[Section]]:
    from protocolscope.reports.runs import read_tracked, run_curve

    cfg = read_config(run)
    episodes = load_episodes(run, n_episodes=n_episodes, seed=seed)
    pairs = sorted((k, json.dumps(v)) for k, v in cfg.items())
    per_row = 4
    pairs += [("", "")] * (-len(pairs) % per_row)
    cells = [sum(pairs[i:i + per_row], ()) for i in range(0, len(pairs), per_row)]
    summary = table(("field", "value") * per_row, cells, left=2 * per_row)
    oracle = episodes.meta.get("oracle_reward")
    reward = float(episodes.episode_reward.mean())
    head = note(f"{_describe(episodes)}. Greedy episodes of {CHECKPOINT_FILE} (epoch "
                f"{episodes.meta.get('epoch')}, seed {seed}, held-out split): mean reward "
                f"{reward:.3f}" + (f", normalised {reward / oracle:.3f}" if oracle else "") + ".")
    sections = [Section("Run", head + summary), curve_section({run.name: run_curve(run)})]
    tracked = tracked_section(read_tracked(run))
    if tracked is not None:
        sections.append(tracked)
    sections += _record_sections(episodes, n_shuffles, seed)
    tl = timeline_section(run, timeline_episodes, seed)
    if tl is not None:
        sections.append(tl)
    return f"Protocol report: {run.name}", sections


def analysis_report(out: Path, n_shuffles: int = 20, seed: int = 0) -> tuple[str, list[Section]]:
    """The report of a ``protocolscope analyze`` output directory."""
    from protocolscope.reports.runs import run_curve

    episodes = Episodes.load(out / "episodes.npz")
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    ckpt = Path(metrics.get("checkpoint", {}).get("path", ""))
    run = ckpt.parent if ckpt.name else None
    curve = run_curve(run) if run is not None and (run / METRICS_FILE).is_file() else {}
    text = (out / "protocol.txt").read_text(encoding="utf-8")
    pngs = sorted(out.glob("*.png"))
    view = pre(text) + "".join(img(p.read_bytes(), p.stem) for p in pngs)
    extra = {}
    for key, value in _flatten(metrics.get("evaluation", {}), "evaluation").items():
        extra[key] = value
    for key, value in _flatten(metrics.get("communication", {}), "communication").items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            extra[key] = value
    sigma = metrics.get("checkpoint", {}).get("config", {}).get("sigma")
    sections = [Section("Checkpoint", note(_describe(episodes) + f"; checkpoint {ckpt}")),
                curve_section({run.name: curve} if curve else {}),
                Section("Protocol (protocolscope analyze)", view),
                protocol_section_generic(episodes),
                metrics_section(episodes, n_shuffles, seed, extra)[0],
                channel_section(episodes, sigma, episodes.method)]
    return f"Protocol report: {out.name}", sections


def protocol_section_generic(episodes: Episodes) -> Section:
    """:func:`protocol_section` without the game's own view (``analyze`` drew that)."""
    section = protocol_section(episodes)
    body = section.body
    start = body.find("<h3>Messages by feature</h3>")
    return Section("Messages by feature", body[start:] if start >= 0 else body)


def _flatten(value: Any, prefix: str) -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}.{k}"))
        return out
    if isinstance(value, list):
        return {}
    return {prefix: value}


def sweep_report(sweep: Path, n_episodes: int = 1000, seed: int = 0,
                 n_shuffles: int = 20) -> tuple[str, list[Section]]:
    from protocolscope.analysis.compare import cluster_protocols
    from protocolscope.analysis.message_table import most_informative_feature
    from protocolscope.analysis.metrics import message_entropy, signalling_information
    from protocolscope.reports.plot import expand_run_dirs, plot_runs
    from protocolscope.reports.runs import run_curve

    runs = expand_run_dirs([sweep])
    ready = [r for r in runs if (r / CHECKPOINT_FILE).is_file()]
    require(ready, f"{sweep}: none of its runs has a {CHECKPOINT_FILE} yet")
    sections = []
    try:
        curves = plot_runs([sweep])
        body = figure(curves.figure, "learning curves") + note(
            "Mean +- sample std over seeds of each configuration's test normalised reward.")
    except ProtocolscopeError as err:
        body = note(f"No learning curves ({err}).")
    sections.append(Section("Learning curves", body))
    records = {r.name: load_episodes(r, n_episodes=n_episodes, seed=seed) for r in ready}
    by_game: dict[str, list[str]] = {}
    for name, ep in records.items():
        by_game.setdefault(ep.game, []).append(name)
    label: dict[str, str] = {}
    cluster_parts = []
    for game, names in by_game.items():
        clusters = cluster_protocols({n: records[n] for n in names})
        for n, lab in zip(clusters.names, clusters.labels, strict=True):
            label[n] = f"{game} #{lab + 1}" if len(by_game) > 1 else f"#{lab + 1}"
        cluster_parts.append(f"<h3>{esc(game)}: {clusters.n_protocols} protocol(s)</h3>"
                             + pre(clusters.to_text()) + figure(clusters.plot(),
                                                                f"{game} protocol agreement"))
        for k, group in enumerate(clusters.groups()):
            rep = records[group[0]]
            cluster_parts.append(f"<h3>{esc(game)} protocol #{k + 1}, as {esc(group[0])} "
                                 "sends it</h3>" + protocol_section(rep).body)
    from protocolscope.analysis.causal import formed_fraction
    from protocolscope.runs.checkpoint import load_checkpoint

    formed = formed_fraction([load_checkpoint(r / CHECKPOINT_FILE) for r in ready],
                             names=[r.name for r in ready], n_episodes=n_episodes, seed=seed)
    rows = []
    for run, test in zip(ready, formed.runs, strict=True):
        ep, cfg, curve = records[run.name], read_config(run), run_curve(run)
        feature = most_informative_feature(ep)
        sig = (signalling_information(ep, feature, n_shuffles=n_shuffles, seed=seed)
               if feature else None)
        final = curve["test_normalised"][-1] if curve else math.nan
        rows.append((run.name, cfg.get("method"), "yes" if cfg.get("share_parameters", True)
                     else "no", cfg.get("seed"), int(curve["epoch"][-1]) if curve else "-",
                     final, label[run.name], f"{'yes' if test.formed else 'no'} "
                     f"({test.drop:.3f})", message_entropy(ep).value,
                     feature or "-", sig.value if sig else math.nan))
    not_ready = [r.name for r in runs if r not in ready]
    runs_body = note("One row per run: its final test reward and the protocol it formed "
                     "(runs with the same number share a protocol up to relabelling of the "
                     "messages and of the agents, docs/analysis.md). " + formed._title()
                     + ": 'formed' is that test, with the shuffle drop.") + table(
        ("run", "method", "sharing", "seed", "epochs", "final test", "protocol", "formed",
         "entropy (bits)", "most informative feature", "bits about it"), rows, left=3)
    if not_ready:
        runs_body += note(f"Without a checkpoint yet: {', '.join(not_ready)}.")
    sections.append(Section("Runs and their protocols", runs_body))
    sections.append(Section("Protocols", "".join(cluster_parts)))
    sections.append(crossplay_section(ready, by_game, n_episodes, seed))
    return f"Sweep report: {sweep.name}", sections


def crossplay_section(runs: list[Path], by_game: dict[str, list[str]], n_episodes: int,
                      seed: int) -> Section:
    """Per game with two runs or more: the cross-play matrices (docs/analysis.md,
    section 12) as heatmaps and a table."""
    from protocolscope.analysis.crossplay import cross_play
    from protocolscope.runs.checkpoint import load_checkpoint

    where = {r.name: r for r in runs}
    parts = [note("Run i's senders with run j's receivers (the diagonal: self-play), raw and "
                  "after the best relabelling of run i's words; docs/analysis.md, section 12.")]
    for game, names in by_game.items():
        if len(names) < 2:
            continue
        try:
            result = cross_play([load_checkpoint(where[n] / CHECKPOINT_FILE) for n in names],
                                names=names, n_episodes=n_episodes, seed=seed)
        except ProtocolscopeError as err:  # e.g. message heads of different widths
            parts.append(note(f"{game}: no cross-play ({err})."))
            continue
        summary = result.summary()
        parts.append(f"<h3>{esc(game)}</h3>" + figure(result.plot(), f"{game} cross-play")
                     + table(("self-play", "cross-play", "relabelled", "compatible groups"),
                             [(summary["self_play"], summary["cross_play"],
                               summary["cross_play_relabelled"],
                               "; ".join("{" + ", ".join(g) + "}"
                                         for g in result.clusters()))], left=0))
    if len(parts) == 1:
        parts.append(note("No game has two runs: nothing to cross-play."))
    return Section("Cross-play", "".join(parts))


def build_report(
    path: str | Path,
    n_episodes: int = 1000,
    seed: int = 0,
    n_shuffles: int = 20,
    timeline_episodes: int = 300,
) -> Report:
    """The report of a record, run, sweep or ``analyze`` directory (module docstring).

    Parameters
    ----------
    path : path
        An episodes ``.npz``, a run directory, a sweep directory or an analysis directory.
    n_episodes : int, default 1000
        Greedy episodes sampled from each checkpoint (held-out split).
    seed : int, default 0
        Seed of the episodes and of the baselines' permutations.
    n_shuffles : int, default 20
        Permutations behind each baseline.
    timeline_episodes : int, default 300
        Episodes sampled from each snapshot of a run.

    Returns
    -------
    Report
    """
    for name, value, low in (("episodes", n_episodes, 1), ("timeline_episodes",
                                                           timeline_episodes, 1),
                             ("n_shuffles", n_shuffles, 0)):  # before any input is read
        require(isinstance(value, int) and not isinstance(value, bool) and value >= low,
                f"{name} must be {'a positive' if low else 'a non-negative'} integer, "
                f"got {value!r}")
    path = Path(path)
    kind = report_kind(path)
    if kind == "record":
        title, sections = record_report(path, n_shuffles, seed)
    elif kind == "run":
        title, sections = run_report(path, n_episodes, seed, n_shuffles, timeline_episodes)
    elif kind == "analysis":
        title, sections = analysis_report(path, n_shuffles, seed)
    else:
        title, sections = sweep_report(path, n_episodes, seed, n_shuffles)
    page = render_page(title, sections, subtitle=str(path))
    return Report(html=page, kind=kind, title=title, sections=tuple(s.title for s in sections),
                  n_images=page.count("<img "))


def write_report(path: str | Path, out: str | Path, **kwargs: Any) -> Report:
    """:func:`build_report`, written atomically to ``out``."""
    check_writable(out)
    report = build_report(path, **kwargs)
    atomic_write_text(out, report.html)
    return report
