"""The claims registry of docs/results.md and docs/beyond_the_paper.md: every number of
their generated tables, one function per claim, over the committed curves.

    python analysis/paper/claims.py            # print every block
    python analysis/paper/claims.py --write    # rewrite the blocks in both pages
    python analysis/paper/claims.py --check    # exit 1 (and show the diff) if a page differs

Each block sits on one of :data:`PAGES`, between two markers, ``<!-- NAME:begin -->`` and
``<!-- NAME:end -->`` (:data:`BLOCKS` names them); ``--write`` replaces what is between
them and nothing else.  ``--results DIR`` and ``--page PATH`` read other curves or one
other page (``tests/test_claims.py`` checks that a changed curve fails ``--check``).

One set of rules serves both pages:

* a configuration's seeds are compared at its *budget*: the last epoch that every seed
  reached (or ``at``, where a row cuts the curves earlier);
* a seed's **final** reward is the mean of its last :data:`LAST` evaluations up to the
  budget (``test_normalised``, greedy, discretised channel);
* spread is the sample standard deviation over seeds (ddof = 1), and every figure says
  how many seeds it is over;
* a seed **reaches** a level when some evaluation up to the budget is at or above it;
  the **median epoch** to a level is the median over *all* seeds of the first such epoch,
  a seed that never reached it counting as later than every other (+infinity): "-" when
  that median is infinite (half or more of the seeds never got there);
* a seed is **solved** when its final reward is at least :data:`SOLVED`;
* two methods are compared by the difference of their mean finals, its 95 % confidence
  interval (Welch-Satterthwaite degrees of freedom) and Welch's t-test
  (``scipy.stats.ttest_ind(..., equal_var=False)``); p >= :data:`ALPHA` reads "not
  significant at N seeds".

Only ``csv``, ``statistics`` and ``scipy.stats`` are used: no torch.
"""

from __future__ import annotations

import argparse
import csv
import difflib
import math
import re
import statistics
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "analysis" / "results"
PAGE = ROOT / "docs" / "results.md"
#: the pages that hold the blocks: the paper's claims, and what goes beyond them
PAGES = (PAGE, ROOT / "docs" / "beyond_the_paper.md")
OUTPUTS = ()  # the blocks go to stdout, or into PAGES with --write

LAST = 5  #: a seed's final reward: the mean of its last LAST evaluations
LEVEL = 0.9  #: "reaches 0.9": the level whose fraction of seeds and median epoch are reported
SOLVED = 0.95  #: a seed whose final reward is at least this is "solved"
ALPHA = 0.05  #: Welch's test at this level; p >= ALPHA reads "not significant at N seeds"
NEVER = math.inf  #: the first epoch at a level of a seed that never reached it


class ClaimError(RuntimeError):
    """A claim's input is missing (a curve file that is not in the results directory)."""


# --- curves -------------------------------------------------------------------------------

Curve = list[dict[str, float]]


def read_curve(path: Path) -> Curve:
    """A learning curve (a run's ``metrics.csv``, copied to ``analysis/results/``): one
    dict per evaluation, every non-empty field as a float."""
    with open(path, encoding="utf-8") as fh:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)}
                for row in csv.DictReader(fh)]


def read_table(results: Path, name: str) -> list[dict[str, str]]:
    """A results table other than a curve (``channel_gap.csv``, ``rules_metrics.csv``)."""
    path = results / name
    if not path.is_file():
        raise ClaimError(f"no {path}")
    with open(path, encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def seed_curves(results: Path, config: str) -> dict[int, Curve]:
    """{seed: curve} of ``results/<config>_s<seed>.csv`` (curves with no evaluation yet, a
    header only, are left out)."""
    pattern = re.compile(rf"{re.escape(config)}_s(\d+)")
    out = {}
    for path in sorted(results.glob(f"{glob_escape(config)}_s*.csv")):
        m = pattern.fullmatch(path.stem)
        if m:
            curve = read_curve(path)
            if curve:
                out[int(m[1])] = curve
    if not out:
        raise ClaimError(f"no curves {results}/{config}_s*.csv")
    return dict(sorted(out.items()))


def glob_escape(text: str) -> str:
    return re.sub(r"([\[\]*?])", r"[\1]", text)


@dataclass
class Group:
    """One configuration's seeds, cut at its budget."""

    config: str
    curves: dict[int, Curve]
    epochs: int

    @property
    def n(self) -> int:
        return len(self.curves)

    @property
    def finals(self) -> list[float]:
        return [final(c) for c in self.curves.values()]

    def first(self, level: float = LEVEL) -> list[float]:
        return [first_epoch(c, level) for c in self.curves.values()]

    def reached(self, level: float = LEVEL) -> int:
        return sum(math.isfinite(e) for e in self.first(level))

    def median(self, level: float = LEVEL) -> float:
        return median_epoch(self.first(level))

    def solved(self) -> int:
        return sum(f >= SOLVED for f in self.finals)

    def mean(self) -> float:
        return statistics.mean(self.finals)

    def column(self, key: str) -> list[list[float]]:
        return [[r[key] for r in c] for c in self.curves.values()]


def group(results: Path, config: str, at: int | None = None) -> Group:
    """The seeds of ``config``, each cut at the budget: the last epoch every seed reached,
    or ``at`` if that is earlier."""
    curves = seed_curves(results, config)
    budget = min(int(c[-1]["epoch"]) for c in curves.values())
    if at is not None:
        budget = min(budget, at)
    cut = {s: [r for r in c if r["epoch"] <= budget] for s, c in curves.items()}
    if any(not c for c in cut.values()):
        raise ClaimError(f"{config}: some seed has no evaluation by epoch {budget}")
    return Group(config, cut, budget)


def final(curve: Curve) -> float:
    """The page's one definition of a seed's final reward."""
    return statistics.mean(r["test_normalised"] for r in curve[-LAST:])


def first_epoch(curve: Curve, level: float) -> float:
    return next((r["epoch"] for r in curve if r["test_normalised"] >= level), NEVER)


def median_epoch(epochs: list[float]) -> float:
    """The page's one rule for medians: over all seeds, never = +infinity."""
    return statistics.median(epochs)


def median_reached(epochs: list[float]) -> float:
    """Deprecated rule, kept for the record: the median over the seeds that reached the
    level only.  Not used on the page (``fig4_target.py`` used it before issue 40)."""
    reached = [e for e in epochs if math.isfinite(e)]
    return statistics.median(reached) if reached else NEVER


# --- formatting ---------------------------------------------------------------------------


def mean_std(values: list[float], digits: int = 3) -> str:
    if len(values) == 1:
        return f"{values[0]:.{digits}f} (1 seed)"
    return f"{statistics.mean(values):.{digits}f} +- {statistics.stdev(values):.{digits}f}"


def per_seed(values: list[float], digits: int = 2) -> str:
    return " / ".join(f"{v:.{digits}f}" for v in values)


def epoch(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{value:,.0f}"


def number(value: int) -> str:
    return f"{value:,}"


def summary(g: Group) -> str:
    """``0.831 +- 0.105 (3 seeds)``."""
    return f"{mean_std(g.finals)} ({g.n} seeds)" if g.n > 1 else mean_std(g.finals)


def reach(g: Group, level: float = LEVEL) -> str:
    """``2 of 3 seeds reach 0.9 (median epoch 3,700)``."""
    return (f"{g.reached(level)} of {g.n} reach {level:g} "
            f"(median epoch {epoch(g.median(level))})")


# --- Welch --------------------------------------------------------------------------------


@dataclass
class Comparison:
    """a - b over seeds: the difference of the means, its 95 % CI, Welch's t-test."""

    diff: float
    low: float
    high: float
    t: float
    df: float
    p: float
    na: int
    nb: int

    @property
    def significant(self) -> bool:
        return self.p < ALPHA

    def seeds(self) -> str:
        return f"{self.na} seeds" if self.na == self.nb else f"{self.na} and {self.nb} seeds"

    def text(self, digits: int = 3) -> str:
        """``+0.786 (95 % CI +0.719 to +0.852; Welch t = 38.52, df = 2.9, p < 0.0001)``;
        ``digits`` = 0 for differences in epochs."""
        if not math.isfinite(self.t):
            return f"{self.diff:+,.{digits}f} (no spread within either group: no test)"
        note = "" if self.significant else f"; not significant at {self.seeds()}"
        return (f"{self.diff:+,.{digits}f} (95 % CI {self.low:+,.{digits}f} to "
                f"{self.high:+,.{digits}f}; Welch t = {self.t:.2f}, df = {self.df:.1f}, "
                f"{p_value(self.p)}{note})")


def p_value(p: float) -> str:
    """``p < 0.0001``, ``p = 0.0031``, ``p = 0.34``."""
    if p < 1e-4:
        return "p < 0.0001"
    if p < 0.01:
        return f"p = {p:.2g}"
    return f"p = {p:.3f}" if 0.04 <= p < 0.06 else f"p = {p:.2f}"  # which side of ALPHA


def welch(a: list[float], b: list[float]) -> Comparison:
    """mean(a) - mean(b), its 95 % confidence interval and Welch's t-test."""
    from scipy import stats

    na, nb = len(a), len(b)
    if na < 2 or nb < 2:
        raise ClaimError("Welch's test needs two or more seeds on each side")
    va, vb = statistics.variance(a), statistics.variance(b)
    diff = statistics.mean(a) - statistics.mean(b)
    se2 = va / na + vb / nb
    if se2 == 0:
        return Comparison(diff, diff, diff, math.nan, math.nan, math.nan, na, nb)
    df = se2 ** 2 / ((va / na) ** 2 / (na - 1) + (vb / nb) ** 2 / (nb - 1))
    test = stats.ttest_ind(a, b, equal_var=False)
    half = float(stats.t.ppf(0.975, df)) * math.sqrt(se2)
    return Comparison(diff, diff - half, diff + half, float(test.statistic), df,
                      float(test.pvalue), na, nb)


def compare(a: Group, b: Group) -> Comparison:
    return welch(a.finals, b.finals)


# --- the claims table ---------------------------------------------------------------------


@dataclass
class Claim:
    figure: str
    paper: str
    measured: str
    verdict: str


CLAIMS: list[Callable[[Path], Claim]] = []


def claim(fn: Callable[[Path], Claim]) -> Callable[[Path], Claim]:
    """Register one row of the claims table (in page order)."""
    CLAIMS.append(fn)
    return fn


def describe(label: str, g: Group) -> str:
    """``DIAL 1.015 +- 0.021 (3 seeds, 2,000 epochs), 3 of 3 solved, 3 of 3 reach 0.9``."""
    return (f"{label} {summary(g)[:-1]}, {number(g.epochs)} epochs): {g.solved()} of {g.n} "
            f"solved, {g.reached()} of {g.n} reach {LEVEL:g}")


SWITCH3 = {"DIAL": "switch3_dial", "DIAL-NS": "switch3_dialns", "RIAL": "switch3_rial",
           "RIAL-NS": "switch3_rialns"}


@claim
def fig3a_all_four_optimal(results: Path) -> Claim:
    groups = {k: group(results, v) for k, v in SWITCH3.items()}
    copy = group(results, "switch3_rialnscopy")
    old_ns = groups["RIAL-NS"]
    try:  # today's defaults, 8 seeds at 5e275ef (analysis/sweeps/switch3_rialns_original.toml)
        ns = group(results, _RIALNS.format(**_TODAY))
    except ClaimError:
        ns = None
    if ns is not None and ns.epochs >= RIALNS_BUDGET:
        groups["RIAL-NS"] = ns
    holds = [k for k, g in groups.items() if g.solved() == g.n]
    fails = [k for k in groups if k not in holds]
    measured = "; ".join(describe(k, g) for k, g in groups.items())
    if groups["RIAL-NS"] is not old_ns:
        measured += (f". RIAL-NS: 8 seeds of today's defaults (revision 5e275ef); the page's "
                     f"earlier 3 seeds, trained at revision f99b1dd (2026-12-14), ended at "
                     f"{summary(old_ns)}, {old_ns.solved()} of {old_ns.n} solved")
    measured += (f". RIAL-NS starts as the original code's -NS agents do (each agent's "
                 f"weights drawn independently). An identical start (`--ns-init copy`, which "
                 f"the original did not use): {summary(copy)}, {copy.solved()} of {copy.n} "
                 "solved")
    verdict = (f"holds for {', '.join(holds)}" if holds else "holds for none")
    if fails:
        ns_now = groups["RIAL-NS"]
        verdict += (f"; **not for {', '.join(fails)}**: with the original's start "
                    f"{ns_now.solved()} of {ns_now.n} seeds end at {SOLVED:g} or above")
    return Claim("3a, Switch n = 3", "all four methods learn an optimal policy in 5k episodes",
                 measured, verdict)


@claim
def fig3a_dial_faster(results: Path) -> Claim:
    dial, rial = group(results, SWITCH3["DIAL"]), group(results, SWITCH3["RIAL"])
    seeds_d = " / ".join(map(epoch, dial.first(SOLVED)))
    seeds_r = " / ".join(map(epoch, rial.first(SOLVED)))
    measured = (f"first epoch >= {SOLVED:g}, median: DIAL {epoch(dial.median(SOLVED))}, RIAL "
                f"{epoch(rial.median(SOLVED))} (per seed {seeds_d} against {seeds_r}, "
                f"evaluations every 100 epochs)")
    a, b = dial.first(SOLVED), rial.first(SOLVED)
    if all(map(math.isfinite, a + b)):
        c = welch(a, b)
        measured += f"; DIAL - RIAL, epochs: {c.text(digits=0)}"
        gap = rial.median(SOLVED) - dial.median(SOLVED)
        verdict = (f"DIAL is faster by {gap:,.0f} epochs on the medians: less than "
                   f"\"substantially\"" + ("" if c.significant else
                                           f", and not significant at {c.seeds()}"))
    else:
        verdict = "not every seed reaches 0.95: no test"
    return Claim("3a", "DIAL with sharing is substantially faster than RIAL", measured, verdict)


@claim
def fig3b_dial_best(results: Path) -> Claim:
    dial, rial = group(results, "switch4_dial50k"), group(results, "switch4_rial50k")
    dial10 = group(results, "switch4_dial", at=10000)
    rial10 = group(results, "switch4_rial", at=10000)
    ns10 = group(results, "switch4_dialns", at=10000)
    best_d, best_r = best_tests(dial), best_tests(rial)
    c50, cbest, c10 = compare(dial, rial), welch(best_d, best_r), compare(dial10, rial10)
    speed = welch(dial.first(), rial.first())
    measured = (f"**50,000 epochs** (populations): DIAL {summary(dial)}, RIAL {summary(rial)}; "
                f"DIAL - RIAL {c50.text()}. DIAL: {reach(dial)}; RIAL: {reach(rial)}; first "
                f"epoch at 0.9, DIAL - RIAL {speed.text(digits=0)}. `best.pt` "
                f"(chosen on validation, reported on test): DIAL {mean_std(best_d)}, RIAL "
                f"{mean_std(best_r)}, DIAL - RIAL {cbest.text()}. 10,000 epochs: DIAL "
                f"{summary(dial10)}, RIAL {summary(rial10)}, DIAL-NS {summary(ns10)}; "
                f"DIAL - RIAL {c10.text()}")
    verdict = (("DIAL reaches 0.9 sooner" if speed.significant and speed.diff < 0 else
                "DIAL reaches 0.9 sooner by the medians, not significantly"
                if dial.median() < rial.median() else "DIAL is not faster")
               + "; which method ends best is "
               + ("settled" if c50.significant or cbest.significant else
                  f"not settled: neither the finals nor `best.pt` differ significantly at "
                  f"{c50.seeds()}"))
    return Claim("3b, Switch n = 4", "DIAL with sharing is best", measured, verdict)


def best_rows(g: Group) -> list[dict]:
    """Each seed's evaluation that ``best.pt`` holds: the first with the best validation
    reward."""
    out = []
    for curve in g.curves.values():
        if "valid_normalised" not in curve[0]:
            raise ClaimError(f"{g.config}: no validation column")
        out.append(max(curve, key=lambda r: (r["valid_normalised"], -r["epoch"])))
    return out


def best_tests(g: Group) -> list[float]:
    """Each seed's test reward at the evaluation ``best.pt`` holds (:func:`best_rows`)."""
    return [r["test_normalised"] for r in best_rows(g)]


@claim
def fig3b_rialns_no_better_than_nocomm(results: Path) -> Claim:
    ns, nocomm = group(results, "switch4_rialns"), group(results, "switch4_nocomm")
    c = compare(ns, nocomm)
    measured = (f"{number(ns.epochs)} epochs: RIAL-NS {summary(ns)}, NoComm {summary(nocomm)};"
                f" RIAL-NS - NoComm {c.text()}")
    verdict = ("holds" if c.diff <= 0 or not c.significant
               else "does not hold: RIAL-NS is significantly above NoComm")
    return Claim("3b", "RIAL-NS does not beat NoComm", measured, verdict)


MS = "fig4t_multi-step_{method}_{cell}"
CD = "fig4t_colour-digit_{method}_{cell}"
CELL_A, CELL_B, CELL_C, CELL_D = ("tbnbatch_px1", "tbninitial_px255", "presetoriginal",
                                  "presetfirst-release")


def pair(results: Path, pattern: str, cell: str, at: int | None = None) -> tuple[Group, Group]:
    return (group(results, pattern.format(method="dial", cell=cell), at),
            group(results, pattern.format(method="rial", cell=cell), at))


@claim
def fig4a_dial_reaches_optimum(results: Path) -> Claim:
    a, _ = pair(results, MS, CELL_A)
    b, _ = pair(results, MS, CELL_B)
    c, _ = pair(results, MS, CELL_C)
    fig4 = group(results, "multistep_dial")
    measured = (f"DIAL at 50,000 epochs, held-out digits: today's defaults (cell a) "
                f"{summary(a)}, {reach(a)}; the original's target (cell b) {summary(b)}, "
                f"{reach(b)}; `--preset original` (cell c) {summary(c)}, {reach(c)}. The "
                f"Figure 4 runs at {number(fig4.epochs)}: {summary(fig4)}, {reach(fig4)}")
    verdict = ("DIAL reaches 0.9 in "
               + ", ".join(f"{g.reached()} of {g.n}" for g in (a, b, c))
               + " seeds (cells a, b, c); none ends above "
               + f"{max(max(g.finals) for g in (a, b, c)):.2f} on held-out digits")
    return Claim("4a, Multi-Step MNIST", "DIAL reaches the optimum (sigma = 0.5)", measured,
                 verdict)


@claim
def fig4a_rial_fails(results: Path) -> Claim:
    _, a = pair(results, MS, CELL_A)
    _, b = pair(results, MS, CELL_B)
    _, c = pair(results, MS, CELL_C)
    measured = (f"RIAL at 50,000 epochs: today's defaults (cell a) {summary(a)}, {reach(a)}; "
                f"the original's target network, eval-mode batch norm on its initial "
                f"statistics and raw pixels (cell b) {summary(b)}, {reach(b)}; `--preset "
                f"original` (cell c) {summary(c)}, {reach(c)}")
    original = ("**holds with the original code's target network**"
                if b.reached() == 0 and c.reached() == 0 else
                "does not hold even with the original code's target network")
    today = ("not with a target that is a lagged copy of the online network"
             if a.reached() > 0 else "and with today's target too")
    verdict = (f"{original} (cells b and c: {b.reached()} of {b.n} and {c.reached()} of {c.n} "
               f"seeds reach 0.9); {today} (cell a: {a.reached()} of {a.n})")
    return Claim("4a", "RIAL fails to learn", measured, verdict)


#: the 3-seed cells of Figure 4 that the DIAL-against-RIAL claims read, with their labels
FIG4_CELLS = (("cell (a), today's defaults", CELL_A), ("cell (b), the original's target", CELL_B),
              ("cell (c), `--preset original`", CELL_C))


@claim
def fig4a_dial_beats_rial(results: Path) -> Claim:
    rows, verdicts = [], []
    for label, cell in FIG4_CELLS:
        d, r = pair(results, MS, cell)
        cmp = compare(d, r)
        rows.append(f"{label}: DIAL {mean_std(d.finals)}, RIAL {mean_std(r.finals)}, "
                    f"DIAL - RIAL {cmp.text()}")
        verdicts.append(order(cmp, label.split(",")[0]))
    return Claim("4a", "DIAL is substantially better than RIAL (50,000 epochs, 3 seeds "
                 "each; the Figure 4 table below)", "; ".join(rows), "; ".join(verdicts))


def order(c: Comparison, label: str) -> str:
    if not c.significant:
        return f"{label}: no significant difference at {c.seeds()}"
    return f"{label}: {'DIAL' if c.diff > 0 else 'RIAL'} ahead ({p_value(c.p)})"


@claim
def fig4a_sharing(results: Path) -> Claim:
    groups = {k: group(results, f"multistep_{k}") for k in ("dial", "dialns", "rial", "rialns",
                                                              "nocomm")}
    dial = compare(groups["dial"], groups["dialns"])
    rial = compare(groups["rial"], groups["rialns"])
    measured = (f"{number(groups['dial'].epochs)} epochs (the Figure 4 runs): DIAL "
                f"{mean_std(groups['dial'].finals)} against DIAL-NS "
                f"{mean_std(groups['dialns'].finals)}, shared - NS {dial.text()}; RIAL "
                f"{mean_std(groups['rial'].finals)} against RIAL-NS "
                f"{mean_std(groups['rialns'].finals)}, {rial.text()}; NoComm "
                f"{summary(groups['nocomm'])}")
    verdict = ("holds" if dial.significant and rial.significant and dial.diff > 0 < rial.diff
               else "holds for " + " and ".join(
                   k for k, c in (("DIAL", dial), ("RIAL", rial)) if c.significant and c.diff > 0)
               + "; the other difference is not significant at " + dial.seeds())
    return Claim("4a", "parameter sharing is crucial", measured, verdict)


@claim
def fig4b_dial_beats_rial(results: Path) -> Claim:
    rows, verdicts = [], []
    d10, r10 = group(results, "colourdigit_dial"), group(results, "colourdigit_rial")
    c10 = compare(d10, r10)
    rows.append(f"the Figure 4 runs, {number(d10.epochs)} epochs: DIAL {mean_std(d10.finals)},"
                f" RIAL {mean_std(r10.finals)}, DIAL - RIAL {c10.text()}")
    verdicts.append(order(c10, "Figure 4 runs at 10k"))
    for label, cell in FIG4_CELLS:
        d, r = pair(results, CD, cell)
        cmp = compare(d, r)
        rows.append(f"{label}, {number(d.epochs)} epochs: DIAL {mean_std(d.finals)} "
                    f"({d.reached()} of {d.n} reach 0.9), RIAL {mean_std(r.finals)} "
                    f"({r.reached()} of {r.n}), DIAL - RIAL {cmp.text()}")
        verdicts.append(order(cmp, label.split(",")[0]))
    eight = []  # the 8-seed cells (analysis/sweeps/fig4_colourdigit_8seeds.toml) done so far
    for label, cell in CD8_CELLS:
        try:
            d, r = (group(results, f"cd8_{m}_{cell}") for m in ("dial", "rial"))
        except ClaimError:
            continue
        if min(d.epochs, r.epochs) < CD8_BUDGET:
            continue
        cmp = compare(d, r)
        short = label.split(" ")[0]
        rows.append(f"**cell {short} with 8 seeds**, {number(d.epochs)} epochs: DIAL "
                    f"{mean_std(d.finals)} ({d.reached()} of {d.n} reach 0.9), RIAL "
                    f"{mean_std(r.finals)} ({r.reached()} of {r.n}), DIAL - RIAL {cmp.text()}")
        verdicts.append(order(cmp, f"cell {short} with 8 seeds"))
        eight.append(short)
    pending = [label.split(" ")[0] for label, _ in CD8_CELLS
               if label.split(" ")[0] not in eight]
    note = (f" (8 seeds: {'cell' if len(pending) == 1 else 'cells'} {', '.join(pending)} "
            "pending)" if pending else "")
    return Claim("4b, Colour-Digit MNIST", "DIAL is substantially better than RIAL",
                 "; ".join(rows), "; ".join(verdicts) + note)


def highest(g: Group) -> list[float]:
    """Each seed's highest evaluation up to the budget."""
    return [max(r["test_normalised"] for r in c) for c in g.curves.values()]


def second_half_minimum(g: Group) -> list[float]:
    """Each seed's lowest evaluation in the second half of its budget."""
    return [min(r["test_normalised"] for r in c if r["epoch"] > g.epochs / 2)
            for c in g.curves.values()]


@claim
def fig4b_rial_fluctuates(results: Path) -> Claim:
    rows, steadier = [], []
    for label, dial, rial in (
            ("Figure 4 runs", group(results, "colourdigit_dial"),
             group(results, "colourdigit_rial")),
            ("cell (a)", *pair(results, CD, CELL_A))):
        rows.append(f"{label}, {number(dial.epochs)} epochs, lowest evaluation of the second "
                    f"half per seed: RIAL {per_seed(second_half_minimum(rial), 3)}, DIAL "
                    f"{per_seed(second_half_minimum(dial), 3)} (highest evaluations: RIAL "
                    f"{per_seed(highest(rial), 3)}, DIAL {per_seed(highest(dial), 3)})")
        steadier.append(min(second_half_minimum(rial)) > min(second_half_minimum(dial)))
    verdict = ("not reproduced: DIAL's discretised curve is the one that dips (one (colour, "
               "parity) cell's message sits at the threshold; below)" if all(steadier) else
               "RIAL's curve dips lower than DIAL's in some runs")
    return Claim("4b", "RIAL's curve fluctuates (local minima)", "; ".join(rows), verdict)


@claim
def fig4b_nocomm(results: Path) -> Claim:
    g = group(results, "colourdigit_nocomm")
    verdict = "holds" if abs(g.mean()) < 0.05 else "does not hold"
    return Claim("4b", "NoComm stays at zero", f"{summary(g)[:-1]}, {number(g.epochs)} epochs)",
                 verdict)


@claim
def fig4b_sharing(results: Path) -> Claim:
    g = {k: group(results, f"colourdigit_{k}") for k in ("dial", "dialns", "rial", "rialns")}
    dial, rial = compare(g["dial"], g["dialns"]), compare(g["rial"], g["rialns"])
    measured = (f"{number(g['dial'].epochs)} epochs: DIAL-NS {summary(g['dialns'])}, RIAL-NS "
                f"{summary(g['rialns'])}; DIAL - DIAL-NS {dial.text()}; RIAL - RIAL-NS "
                f"{rial.text()}. The shipped -NS checkpoints pair a parity sender with a colour "
                f"sender, a pair worth 0.75 at best")
    ok = all(c.significant and c.diff > 0 for c in (dial, rial))
    return Claim("4b", "parameter sharing is crucial", measured,
                 "holds, and explained" if ok else "not significant for both methods")


def channel_rows(results: Path, config: str) -> list[dict[str, str]]:
    rows = [r for r in read_table(results, "channel_gap.csv")
            if re.fullmatch(rf"{re.escape(config)}_s\d+", r["run"])]
    if not rows:
        raise ClaimError(f"no {config} rows in channel_gap.csv")
    return sorted(rows, key=lambda r: int(r["seed"]))


@claim
def fig5_noise(results: Path) -> Claim:
    noisy, plain = group(results, "switch3_dial"), group(results, "switch3_dialsigma0")
    near2 = [100 * float(r["near_threshold"]) for r in channel_rows(results, "switch3_dial")]
    rows0 = channel_rows(results, "switch3_dialsigma0")
    near0 = [100 * float(r["near_threshold"]) for r in rows0]
    c = compare(noisy, plain)
    noisy0 = " / ".join(f"{float(r['noisy']):.2f}" for r in rows0)
    discrete0 = " / ".join(f"{float(r['discrete']):.2f}" for r in rows0)
    measured = (f"received activations within 1 of the threshold (2,000 episodes of each final"
                f" checkpoint): sigma = 2: {' / '.join(f'{v:.0f}' for v in near2)} %; sigma = 0: "
                f"{' / '.join(f'{v:.0f}' for v in near0)} %. sigma = 0 through the noisy "
                f"channel {noisy0}, through the threshold {discrete0}. Finals "
                f"({number(plain.epochs)} epochs): sigma = 2 {mean_std(noisy.finals)}, sigma = "
                f"0 {mean_std(plain.finals)}, difference {c.text()}")
    verdict = (f"the mechanism holds (no noise: activations at the threshold); the "
               f"discretised protocol survives in {plain.solved()} of {plain.n} seeds without "
               f"noise" + ("" if c.significant else
                           f", a loss that is not significant at {c.seeds()}"))
    return Claim("5", "without noise DIAL learns centred activations; noise forces two modes; "
                 "noise is essential", measured, verdict)


@claim
def appc_ratio(results: Path) -> Claim:
    cells = appc_cells(results)
    half = [cells[(s, 0.5)] for s in (2, 3, 4, 5)]
    zero = [statistics.mean(cell["ratio"]) for (_, sig), cell in cells.items() if sig == 0.0]
    two = [cells[(s, 2.0)] for s in (2, 5)]
    measured = ("test / train at sigma = 0.5: "
                + ", ".join(f"{statistics.mean(c['ratio']):.2f}" for c in half)
                + f" for 1 to 4 bits ({', '.join(str(len(c['ratio'])) for c in half)} seeds); "
                f"sigma = 0 (cell means): {min(zero):.2f} to {max(zero):.2f}; sigma = 2: "
                + " and ".join(f"{statistics.mean(c['ratio']):.2f}" for c in two)
                + f" with 1 and 4 bits ({number(APPC_EPOCHS)} epochs)")
    return Claim("App. C", "test / train ratio at sigma = 0.5: ~0.7 with 1 bit, > 1 with 4 "
                 "bits; no regularisation without noise; enough noise always regularises",
                 measured, "holds qualitatively: the ratio rises with the bits and with the "
                 "noise (1 to 3 seeds a cell: no test)")


@claim
def appb_parity(results: Path) -> Claim:
    dial, rial = group(results, "parity_dial"), group(results, "parity_rial")
    measured = (f"{number(rial.epochs)} epochs: RIAL {summary(rial)}, {reach(rial)}; DIAL "
                f"{summary(dial)}, {reach(dial)}")
    verdict = ("does not hold: RIAL learns" if rial.reached() == rial.n
               else f"RIAL learns in {rial.reached()} of {rial.n} seeds")
    return Claim("App. B, Parity", "RIAL cannot learn (the sender's TD error cancels)",
                 measured, verdict)


def claims_block(results: Path) -> str:
    lines = ["| figure | the paper says | protocolscope measures | verdict |",
             "|---|---|---|---|"]
    for fn in CLAIMS:
        c = fn(results)
        lines.append(f"| {c.figure} | {c.paper} | {c.measured} | {c.verdict} |")
    return "\n".join(lines)


# --- the summary table --------------------------------------------------------------------

SUMMARY = ("switch3_dial", "switch3_dialns", "switch3_rial", "switch3_rialns",
           "switch3_rialnscopy", "switch3_nocomm", "switch3_dialsigma0",
           "switch4_dial", "switch4_rial", "switch4_dial50k", "switch4_rial50k",
           "switch4_dialns", "switch4_rialns", "switch4_rialnscopy", "switch4_nocomm",
           "parity_dial", "parity_rial",
           "multistep_dial", "multistep_rial", "multistep_dialns", "multistep_rialns",
           "multistep_nocomm", "multistep_dialsigma1", "multistep_rialmom95",
           "colourdigit_dial", "colourdigit_rial", "colourdigit_dialns", "colourdigit_rialns",
           "colourdigit_dialnscopy", "colourdigit_rialnscopy", "colourdigit_nocomm")


def summary_block(results: Path) -> str:
    lines = ["| configuration | seeds | epochs | final (mean +- std) | per seed | solved "
             f"| reach {LEVEL:g} | median epoch to {LEVEL:g} | median epoch to {SOLVED:g} |",
             "|---|---|---|---|---|---|---|---|---|"]
    for config in SUMMARY:
        g = group(results, config)
        lines.append(f"| {config} | {g.n} | {number(g.epochs)} | {mean_std(g.finals)} "
                     f"| {per_seed(g.finals)} | {g.solved()} of {g.n} | {g.reached()} of {g.n} "
                     f"| {epoch(g.median())} | {epoch(g.median(SOLVED))} |")
    return "\n".join(lines)


# --- the Figure 4 table -------------------------------------------------------------------

FIG4_ROWS = (  # (game, label, dial config, rial config, budgets)
    ("Multi-Step", "(a) today's defaults, Figure 4 runs", "multistep_dial", "multistep_rial",
     (None,)),
    ("Multi-Step", "(a) today's defaults", MS.format(method="dial", cell=CELL_A),
     MS.format(method="rial", cell=CELL_A), (10000, 20000, None)),
    ("Multi-Step", "(b) original target, raw pixels", MS.format(method="dial", cell=CELL_B),
     MS.format(method="rial", cell=CELL_B), (10000, 20000, None)),
    ("Multi-Step", "(c) `--preset original`", MS.format(method="dial", cell=CELL_C),
     MS.format(method="rial", cell=CELL_C), (10000, 20000, None)),
    ("Multi-Step", "(c) with `--receiver-layout slot`",
     MS.format(method="dial", cell="presetoriginal_rlslot_stper-agent_guniform_torch7"),
     MS.format(method="rial", cell="presetoriginal_rlslot_stper-agent_guniform_torch7"),
     (None,)),
    ("Multi-Step", "(d) `--preset first-release`", MS.format(method="dial", cell=CELL_D),
     MS.format(method="rial", cell=CELL_D), (None,)),
    ("Colour-Digit", "(a) today's defaults, Figure 4 runs", "colourdigit_dial",
     "colourdigit_rial", (None,)),
    ("Colour-Digit", "(a) today's defaults", CD.format(method="dial", cell=CELL_A),
     CD.format(method="rial", cell=CELL_A), (10000, None)),
    ("Colour-Digit", "(b) original target, raw pixels", CD.format(method="dial", cell=CELL_B),
     CD.format(method="rial", cell=CELL_B), (10000, None)),
    ("Colour-Digit", "(c) `--preset original`", CD.format(method="dial", cell=CELL_C),
     CD.format(method="rial", cell=CELL_C), (10000, None)),
    ("Colour-Digit", "(d) `--preset first-release`", CD.format(method="dial", cell=CELL_D),
     CD.format(method="rial", cell=CELL_D), (None,)),
)


#: fig4_differences_rest.toml's rows, cell (c) with one setting at today's value, at
#: 20,000 epochs: (label, cell); a row still training says so
FIG4_DIFFERENCES = (
    ("(c) with `--bn-stats pooled`", "presetoriginal_rlfull_stpooled_guniform_torch7"),
    ("(c) with `--bn-gamma-init one`", "presetoriginal_rlfull_stper-agent_gone_torch7"),
    ("(c) with `--gru pytorch`", "presetoriginal_rlfull_stper-agent_guniform_pytorch"),
)
DIFFERENCES_BUDGET = 20000


def _difference_row(results: Path, label: str, cell: str) -> str:
    found = []
    for method in ("dial", "rial"):
        try:
            found.append(group(results, MS.format(method=method, cell=cell)))
        except ClaimError:
            found.append(None)
    texts = []
    for g in found:
        if g is None:
            texts.append("not started")
        else:
            state = "" if g.epochs >= DIFFERENCES_BUDGET else " (still training)"
            texts.append(f"{mean_std(g.finals)} ({per_seed(g.finals)}){state}")
    d, r = found
    done = all(g is not None and g.epochs >= DIFFERENCES_BUDGET for g in found)
    epochs = ", ".join(number(g.epochs) if g else "-" for g in found)
    reach_text = ", ".join(f"{g.reached()} of {g.n}" if g else "-" for g in found)
    medians = ", ".join(epoch(g.median()) if g else "-" for g in found)
    versus = compare(d, r).text() if done else "waits for both"
    return (f"| Multi-Step | {label} | {epochs} | {texts[0]} | {texts[1]} | {reach_text} "
            f"| {medians} | {versus} |")


#: switch5.toml's methods from scratch, switch5_grow.toml's DIAL from the n = 4 network and
#: switch5_eps.toml's with epsilon 0.01
SWITCH5_ROWS = (("DIAL", "switch5_dial"), ("RIAL", "switch5_rial"),
                ("DIAL from n = 4 (`--init-grow`)", "switch5grow_dial"),
                ("DIAL, epsilon 0.01", "switch5eps_dial"))


def switch5_block(results: Path) -> str:
    """Switch n = 5 (issue 43), DIAL and RIAL as far as they have trained: finals at each
    method's budget, the fraction of seeds at 0.9, and each seed's ``best.pt`` (chosen on
    validation; its test reward is that evaluation's, on the 1,000 test episodes)."""
    lines = ["| method | seeds | epochs | final (per seed) | reach 0.9 | median epoch to 0.9 "
             "| `best.pt` per seed: epoch, validation, test | `best.pt` test >= 0.9 |",
             "|---|---|---|---|---|---|---|---|"]
    for label, config in SWITCH5_ROWS:
        try:
            g = group(results, config)
        except ClaimError:
            lines.append(f"| {label} | - | - | not started | - | - | - | - |")
            continue
        best = best_rows(g)
        kept = "; ".join(f"{number(int(b['epoch']))}, {b['valid_normalised']:.3f}, "
                         f"{b['test_normalised']:.3f}" for b in best)
        good = sum(b["test_normalised"] >= LEVEL for b in best)
        lines.append(f"| {label} | {g.n} | {number(g.epochs)} | {mean_std(g.finals)} "
                     f"({per_seed(g.finals)}) | {g.reached()} of {g.n} | {epoch(g.median())} "
                     f"| {kept} | {good} of {g.n} |")
    return "\n".join(lines)


def differences_block(results: Path) -> str:
    """Each of the original's settings put back to today's value alone, against cell (c)
    itself, both cut at :data:`DIFFERENCES_BUDGET`: does one setting decide either method?"""
    rows = (("`--receiver-layout slot`", "presetoriginal_rlslot_stper-agent_guniform_torch7"),
            *((label.removeprefix("(c) with "), cell) for label, cell in FIG4_DIFFERENCES))
    lines = ["| Multi-Step, `--preset original` with | DIAL final | DIAL: with - without "
             "(95 % CI; Welch) | RIAL final | RIAL: with - without (95 % CI; Welch) |",
             "|---|---|---|---|---|"]
    base = {m: group(results, MS.format(method=m, cell=CELL_C), at=DIFFERENCES_BUDGET)
            for m in ("dial", "rial")}
    lines.append(f"| nothing (cell c) | {mean_std(base['dial'].finals)} | - "
                 f"| {mean_std(base['rial'].finals)} | - |")
    for label, cell in rows:
        cells = []
        for m in ("dial", "rial"):
            g = group(results, MS.format(method=m, cell=cell), at=DIFFERENCES_BUDGET)
            cells += [mean_std(g.finals), compare(g, base[m]).text()]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def fig4_block(results: Path) -> str:
    lines = ["| game | cell | epochs | DIAL final (per seed) | RIAL final (per seed) "
             f"| reach {LEVEL:g}: DIAL, RIAL | median epoch to {LEVEL:g}: DIAL, RIAL "
             "| DIAL - RIAL (95 % CI; Welch) |",
             "|---|---|---|---|---|---|---|---|"]
    for game, label, dial_config, rial_config, budgets in FIG4_ROWS:
        if label.startswith("(d)") and game == "Multi-Step":
            lines += [_difference_row(results, lab, cell) for lab, cell in FIG4_DIFFERENCES]
        for at in budgets:
            d, r = group(results, dial_config, at), group(results, rial_config, at)
            lines.append(
                f"| {game} | {label} | {number(min(d.epochs, r.epochs))} "
                f"| {mean_std(d.finals)} ({per_seed(d.finals)}) "
                f"| {mean_std(r.finals)} ({per_seed(r.finals)}) "
                f"| {d.reached()} of {d.n}, {r.reached()} of {r.n} "
                f"| {epoch(d.median())}, {epoch(r.median())} | {compare(d, r).text()} |")
    return "\n".join(lines)


# --- Switch n = 4 in detail ---------------------------------------------------------------


def switch4_block(results: Path) -> str:
    """The sentences of the Switch n = 4 section that quote single evaluations."""
    lines = []
    dial20 = group(results, "switch4_dial")
    for seed, curve in dial20.curves.items():
        top = max(curve, key=lambda r: r["test_normalised"])
        high = [r for r in curve if r["test_normalised"] >= SOLVED]
        lines.append(f"* `switch4_dial` seed {seed}, {number(dial20.epochs)} epochs: "
                     f"{len(high)} of {len(curve)} evaluations at or above {SOLVED:g}"
                     + (f" (the first at epoch {number(int(high[0]['epoch']))})" if high else "")
                     + f"; the highest {top['test_normalised']:.3f} at epoch "
                       f"{number(int(top['epoch']))}.")
    dial50 = group(results, "switch4_dial50k")
    for seed, curve in dial50.curves.items():
        late = [r for r in curve if r["epoch"] > 20000]
        low = min(late, key=lambda r: r["test_normalised"])
        lines.append(f"* `switch4_dial50k` seed {seed}: after epoch 20,000, "
                     f"{sum(r['test_normalised'] < 0.5 for r in late)} of {len(late)} "
                     f"evaluations below 0.5 and {sum(r['test_normalised'] < 0.75 for r in late)}"
                     f" below 0.75, the lowest {low['test_normalised']:.3f} at epoch "
                     f"{number(int(low['epoch']))}; the last evaluation "
                     f"{curve[-1]['test_normalised']:.3f}.")
    rial50 = group(results, "switch4_rial50k")
    lasts = {k: [c[-1]["test_normalised"] for c in g.curves.values()]
             for k, g in (("DIAL", dial50), ("RIAL", rial50))}
    lines.append(f"* The last evaluation at 50,000 epochs: DIAL {mean_std(lasts['DIAL'])}, RIAL "
                 f"{mean_std(lasts['RIAL'])} ({dial50.n} seeds each); DIAL - RIAL "
                 f"{welch(lasts['DIAL'], lasts['RIAL']).text()}.")
    d20, r20 = group(results, "switch4_dial50k", 20000), group(results, "switch4_rial50k", 20000)
    lines.append(f"* The 50,000-epoch populations cut at 20,000: DIAL {mean_std(d20.finals)}, RIAL "
                 f"{mean_std(r20.finals)}, against the single runs' {mean_std(dial20.finals)} and "
                 f"{mean_std(group(results, 'switch4_rial').finals)}.")
    return "\n".join(lines)


# --- the test channels of the Figure 4 cells ----------------------------------------------

CHANNEL_FILES = ("fig4t_channels_ms_dial.csv", "fig4t_channels_ms_rial.csv",
                 "fig4t_channels_cd.csv")
CHANNEL_NAME = re.compile(r"(?P<game>[a-z-]+?)_(?P<method>dial|rial)_(?P<cell>.+)_s(?P<seed>\d+)")
CELL_LABELS = {CELL_A: "(a) today's defaults", CELL_B: "(b) original target, raw pixels",
               CELL_C: "(c) `--preset original`", CELL_D: "(d) `--preset first-release`"}


def channels_block(results: Path) -> str:
    """Each cell's final checkpoints (held-out digits, 2,000 episodes) through the threshold
    and, for DIAL, through the continuous channel; DIAL's continuous channel against RIAL."""
    cells: dict[tuple[str, str, str], list[dict[str, str]]] = {}
    for name in CHANNEL_FILES:
        for row in read_table(results, name):
            m = CHANNEL_NAME.fullmatch(row["run"])
            if m and m["cell"] in CELL_LABELS:
                cells.setdefault((m["game"], m["cell"], m["method"]), []).append(row)
    lines = ["| game | cell | epochs | DIAL, threshold | DIAL, continuous | RIAL (threshold) "
             "| DIAL continuous - RIAL (95 % CI; Welch) |", "|---|---|---|---|---|---|---|"]
    for game in ("multi-step", "colour-digit"):
        for cell, label in CELL_LABELS.items():
            dial, rial = cells.get((game, cell, "dial")), cells.get((game, cell, "rial"))
            if not dial or not rial:
                continue
            thr = [float(r["test_discrete"]) for r in dial]
            cont = [float(r["test_continuous"]) for r in dial]
            rth = [float(r["test_discrete"]) for r in rial]
            lines.append(f"| {game} | {label} | {number(int(dial[0]['epoch']))} "
                         f"| {mean_std(thr)} | {mean_std(cont)} | {mean_std(rth)} "
                         f"| {welch(cont, rth).text()} |")
    return "\n".join(lines)


# --- MPE ----------------------------------------------------------------------------------

SL, REF = "mpe_speaker_listener_", "mpe_reference_"
MPE_ROWS = (  # (game, label, config, epochs, against label, against config, its epochs)
    ("speaker-listener", "the paper's learner: DIAL", "mpe_sl_dial", 350, "NoComm",
     "mpe_sl_nocomm", 350),
    ("speaker-listener", "the paper's learner: RIAL", "mpe_sl_rial", 350, "NoComm",
     "mpe_sl_nocomm", 350),
    ("speaker-listener", "DIAL", SL + "dial", 1000, "NoComm", SL + "nocomm", 1000),
    ("speaker-listener", "DIAL, sigma 0.5", SL + "dialsigma05", 1000, "NoComm", SL + "nocomm",
     1000),
    ("speaker-listener", "RIAL", SL + "rial", 1000, "NoComm", SL + "nocomm", 1000),
    ("speaker-listener", "DIAL", SL + "dial", 1500, "NoComm", SL + "nocomm", 1500),
    ("speaker-listener", "DIAL, sigma 0, per-agent statistics", SL + "dialsigma0pa", 600,
     "DIAL", SL + "dial", 600),
    ("speaker-listener", "scripted speaker (a perfect code)", SL + "scripted", 1000, "NoComm",
     SL + "nocomm", 1000),
    ("speaker-listener", "DIAL, B = 16", SL + "dialb16", 2500, "NoComm, B = 16",
     SL + "nocommb16", 2500),
    ("speaker-listener", "scripted speaker, B = 16", SL + "scriptedb16", 2500, "NoComm, B = 16",
     SL + "nocommb16", 2500),
    ("speaker-listener", "DIAL from one listener (1,000 + 2,000)", SL + "dialwarm", 2000,
     "NoComm", SL + "nocomm", 3000),
    ("speaker-listener", "DIAL, two stages, each seed its own (1,000 + 2,000)",
     SL + "dialtwostage", 2000, "NoComm", SL + "nocomm", 3000),
    ("reference", "DIAL", REF + "dial", 600, "NoComm", REF + "nocomm", 600),
    ("reference", "RIAL", REF + "rial", 600, "NoComm", REF + "nocomm", 600),
    ("reference", "DIAL from one first stage (600 + 600)", REF + "dialwarm", 600, "NoComm",
     REF + "nocomm", 1200),
    ("reference", "scripted speakers (the first stage)", REF + "scriptedlong", 3000, "NoComm",
     REF + "nocommlong", 3000),
    ("reference", "DIAL, two stages (3,000 + 1,200)", REF + "dialtwostage", 1200, "NoComm",
     REF + "nocommlong", 4200),
    ("reference", "DIAL, two stages (3,000 + 2,000)", REF + "dialtwostage", 2000, "NoComm",
     REF + "nocommlong", 5000),
    ("reference", "DIAL, two stages (3,000 + 3,000)", REF + "dialtwostage", 3000, "NoComm",
     REF + "nocommlong", 6000),
)


def mpe_block(results: Path) -> str:
    lines = ["| game | run | epochs | final (normalised) | per seed | against | its epochs "
             "| its final | difference (95 % CI; Welch) |", "|---|---|---|---|---|---|---|---|---|"]
    for game, label, config, at, other, other_config, other_at in MPE_ROWS:
        g, h = group(results, config, at), group(results, other_config, other_at)
        lines.append(f"| {game} | {label} | {number(g.epochs)} | {mean_std(g.finals)} "
                     f"| {per_seed(g.finals)} | {other} | {number(h.epochs)} "
                     f"| {mean_std(h.finals)} | {compare(g, h).text()} |")
    return "\n".join(lines)


# --- Appendix C ---------------------------------------------------------------------------

APPC = re.compile(r"appc_steps(?P<steps>\d+)_sigma(?P<sigma>[0-9.]+)")
#: the Figure 4a runs that fill two cells of the sweep
APPC_ALIASES = {"multistep_dial": (5, 0.5), "multistep_dialsigma1": (5, 1.0)}
#: the best normalised reward of any binary code with steps - 1 bits
#: (``protocolscope.analysis.code_ceiling``: 2 ** bits of the 10 digits can be named)
CEILING = {steps: min(2 ** (steps - 1), 10) / 10 for steps in (2, 3, 4, 5)}
APPC_EPOCHS = 20000


def appc_cells(results: Path) -> dict[tuple[int, float], dict[str, list[float]]]:
    """{(steps, sigma): {"ratio", "train", "test", "epochs"}}: per seed, the final greedy
    test reward over the final training reward (``test_reward`` / ``train_reward``, the
    mean of the last five evaluations, the curves cut at 20,000 epochs)."""
    configs: dict[str, tuple[int, float]] = dict(APPC_ALIASES)
    for path in results.glob("appc_steps*_s*.csv"):
        m = APPC.fullmatch(path.stem.rsplit("_s", 1)[0])
        if m:
            configs[m[0]] = (int(m["steps"]), float(m["sigma"]))
    cells: dict[tuple[int, float], dict[str, list[float]]] = {}
    for config, key in sorted(configs.items()):
        g = group(results, config, at=APPC_EPOCHS)
        cell = cells.setdefault(key, {"ratio": [], "train": [], "test": [], "epochs": []})
        for curve in g.curves.values():
            test = statistics.mean(r["test_reward"] for r in curve[-LAST:])
            train = statistics.mean(r["train_reward"] for r in curve[-LAST:])
            cell["ratio"].append(test / train if train > 0 else math.nan)
            cell["train"].append(train)
            cell["test"].append(test)
            cell["epochs"].append(g.epochs)
    return dict(sorted(cells.items()))


def appc_block(results: Path) -> str:
    final_eval: dict[tuple[int, float], list[float]] = {}
    for row in read_table(results, "appc_final_eval.csv"):
        key = (int(row["steps"]), float(row["sigma"]))
        final_eval.setdefault(key, []).append(float(row["train_discrete"])
                                              / float(row["train_noisy"]))
    lines = ["| steps | sigma | seeds | epochs | ceiling | train (noisy) | test (discrete) "
             "| test / train | test / ceiling | training digits: discrete / noisy |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for (steps, sigma), cell in appc_cells(results).items():
        train, test = statistics.mean(cell["train"]), statistics.mean(cell["test"])
        over = " (over)" if train > CEILING[steps] else ""
        ev = final_eval.get((steps, sigma), [])
        lines.append(f"| {steps} | {sigma:g} | {len(cell['ratio'])} | "
                     f"{number(int(min(cell['epochs'])))} | {CEILING[steps]:.1f} | "
                     f"{train:.3f}{over} | {test:.3f} | {plain_mean_std(cell['ratio'])} | "
                     f"{test / CEILING[steps]:.3f} | {plain_mean_std(ev) if ev else '-'} |")
    return "\n".join(lines)


def plain_mean_std(values: list[float]) -> str:
    return (f"{values[0]:.3f}" if len(values) == 1 else
            f"{statistics.mean(values):.3f} +- {statistics.stdev(values):.3f}")


# --- learning rules -----------------------------------------------------------------------

RULE_GAMES = ("lewis", "lewis4", "switch", "parity", "colour-digit", "colour-digit-symbols")
#: pg-textbook: 0.2.0's pg (``--no-advantage-norm``), whose curves were collected before
#: pg standardised its advantages; ppo, ppo-words and the fixed pg: learning_rules_ppo.toml;
#: ppo-words-ent05: ppo-words with --entropy-coef 0.05 (lewis*_ppo_words_entropy.toml)
RULE_METHODS = ("dial", "rial", "pg-textbook", "pg", "gumbel", "ppo", "ppo-words",
                "ppo-words-ent05")


def rules_block(results: Path) -> str:
    metrics = {r["run"]: r for r in read_table(results, "rules_metrics.csv")}
    lines = ["| game | method | seeds | epochs | final (mean +- std) | reach 0.9 "
             "| median epoch to 0.9 | signalling information, bits (shuffled baseline) |",
             "|---|---|---|---|---|---|---|---|"]
    for game in RULE_GAMES:
        for method in RULE_METHODS:
            try:
                g = group(results, f"rules_{game}_{method}")
            except ClaimError:  # not trained on this game (lewis4: the baselines only)
                continue
            info, base = [], []
            for seed in g.curves:
                row = metrics.get(f"rules_{game}_{method}_s{seed}")
                if row is None:
                    raise ClaimError(f"no rules_{game}_{method}_s{seed} in rules_metrics.csv")
                info.append(float(row["signalling_information"]))
                base.append(float(row["signalling_information_baseline"]))
            lines.append(f"| {game} | {method} | {g.n} | {number(g.epochs)} "
                         f"| {mean_std(g.finals)} | {g.reached()} of {g.n} "
                         f"| {epoch(g.median())} | {plain_mean_std(info)} "
                         f"({plain_mean_std(base)}) |")
    return "\n".join(lines)


# --- Colour-Digit with 8 seeds (issue 40, item 3) ------------------------------------------

#: the cells of analysis/sweeps/fig4_colourdigit_8seeds.toml, by their run names' middle
CD8_CELLS = (("(a) today's defaults", "presetNone_tbnbatch_px1"),
             ("(b) `--target-bn initial --pixel-scale 255`", "presetNone_tbninitial_px255"),
             ("(c) `--preset original`", "presetoriginal_tbninitial_px255"))
CD8_BUDGET = 20000


def cd8_block(results: Path) -> str:
    """Colour-Digit at 20,000 epochs with 8 seeds a cell: finals, the fraction of seeds at
    0.9, DIAL - RIAL with Welch's test; a cell still training is cut where its seeds are."""
    lines = ["| cell | epochs (DIAL, RIAL) | DIAL final (per seed) | RIAL final (per seed) "
             f"| reach {LEVEL:g}: DIAL, RIAL | DIAL - RIAL (95 % CI; Welch) |",
             "|---|---|---|---|---|---|"]
    for label, cell in CD8_CELLS:
        found = {}
        for method in ("dial", "rial"):
            try:
                found[method] = group(results, f"cd8_{method}_{cell}")
            except ClaimError:  # not started yet
                found[method] = None
        if not any(found.values()):
            lines.append(f"| {label} | not started | | | | |")
            continue
        d, r = found["dial"], found["rial"]

        def cells(g: Group | None) -> tuple[str, str]:
            if g is None:
                return "-", "not started"
            state = "" if g.epochs >= CD8_BUDGET else " (still training)"
            return number(g.epochs), f"{mean_std(g.finals)} ({per_seed(g.finals)}){state}"

        (de, dt), (re_, rt) = cells(d), cells(r)
        reach_text = ", ".join(f"{g.reached()} of {g.n}" if g else "-" for g in (d, r))
        done = d is not None and r is not None and min(d.epochs, r.epochs) >= CD8_BUDGET
        versus = compare(d, r).text() if done else "waits for both cells"
        lines.append(f"| {label} | {de}, {re_} | {dt} | {rt} | {reach_text} | {versus} |")
    return "\n".join(lines)


# --- teaching fresh receivers (issue 42, item 2) -------------------------------------------

#: the cases of analysis/paper/teaching.py, in its order: (curve file, what was taught)
TEACH_CASES = (
    ("switch3_dial", "Switch n = 3 DIAL, 4 seeds"), ("switch3_dialns", "Switch n = 3 DIAL-NS"),
    ("switch3_rial", "Switch n = 3 RIAL"), ("switch3_rialns", "Switch n = 3 RIAL-NS"),
    ("switch3_gumbel", "Switch n = 3 Gumbel"), ("switch3_pg", "Switch n = 3 pg"),
    ("lewis_dial", "Lewis DIAL"), ("multistep_dial", "Multi-Step DIAL, seeds 0 and 1"),
    ("colourdigit_dial", "Colour-Digit DIAL"))


def teaching_block(results: Path) -> str:
    """Fresh receivers taught by each shipped run's frozen senders: the run's own score,
    and per condition the final greedy score and the first epoch at 0.9 x own."""
    lines = ["| taught | run | own | protocol: final (epoch at 0.9 x own) | shuffled | nocomm |",
             "|---|---|---|---|---|---|"]
    for case, label in TEACH_CASES:
        rows = read_table(results, f"teach_{case}.csv")
        runs: dict[str, dict[str, list[tuple[int, float]]]] = {}
        own: dict[str, float] = {}
        for row in rows:
            runs.setdefault(row["run"], {}).setdefault(row["condition"], []).append(
                (int(row["epoch"]), float(row["normalised_reward"])))
            own[row["run"]] = float(row["own"])
        for run, conditions in runs.items():
            cells = []
            for condition in ("protocol", "shuffled", "nocomm"):
                curve = conditions[condition]
                at = next((e for e, v in curve if v >= 0.9 * own[run]), None)
                cells.append(f"{curve[-1][1]:.3f} ({'-' if at is None else number(at)})")
            lines.append(f"| {label} | `{run}` | {own[run]:.3f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- MPE from scratch (issue 41, item 3) ---------------------------------------------------


def mpe_scratch_block(results: Path) -> str:
    """The side-by-side table of ``mpe_scratch.csv`` (analysis/paper/mpe_scratch.py)."""
    from mpe_scratch import table_text

    path = results / "mpe_scratch.csv"
    if not path.is_file():
        raise ClaimError(f"no {path}")
    return table_text(path)


# --- Switch n = 3 RIAL-NS under the original's settings (issue 40, item 2) -----------------

_RIALNS = "rialns_p{p}_be{be}_mr{mr}_tb{tb}_g{g}_{gru}_rr{rr}_aq{aq}_gc{gc}_gv{gv}_ls{ls}"
_TODAY = dict(p="None", be="running", mr="False", tb="batch", g="one", gru="pytorch",
              rr="bits", aq="False", gc="10", gv="0", ls="1")
#: the cells of analysis/sweeps/switch3_rialns_original.toml, in its order
RIALNS_CELLS = (
    ("today's defaults", {}),
    ("`--preset original`", dict(p="original", be="batch", mr="True", tb="initial",
                                 g="uniform", gru="torch7", rr="one-hot", aq="True", gc="0",
                                 gv="10", ls="0.5")),
    ("the original's clipping (`--grad-clip 0 --grad-clip-value 10`)", dict(gc="0", gv="10")),
    ("`--bn-eval batch`", dict(be="batch")),
    ("`--message-relu`", dict(mr="True")),
    ("`--target-bn initial`", dict(tb="initial")),
    ("`--bn-gamma-init uniform`", dict(g="uniform")),
    ("`--gru torch7`", dict(gru="torch7")),
    ("`--rial-receiver one-hot`", dict(rr="one-hot")),
    ("`--rial-avg-q`", dict(aq="True")),
    ("`--loss-scale 0.5`", dict(ls="0.5")),
)
RIALNS_BUDGET = 5000


def rialns_block(results: Path) -> str:
    """Each cell's 8 seeds: final, how many end solved (>= 0.95) and reach 0.95 once, and
    the difference from today's defaults with Welch's test once both have finished."""
    lines = ["| RIAL-NS, Switch n = 3, with | epochs | final (per seed) | end >= 0.95 "
             "| ever >= 0.95 | against today's defaults (95 % CI; Welch) |",
             "|---|---|---|---|---|---|"]
    groups = {}
    for label, change in RIALNS_CELLS:
        try:
            groups[label] = group(results, _RIALNS.format(**{**_TODAY, **change}))
        except ClaimError:
            groups[label] = None
    base = groups[RIALNS_CELLS[0][0]]
    unrun = [label for label, _ in RIALNS_CELLS if groups[label] is None]
    for label, _ in RIALNS_CELLS:
        g = groups[label]
        if g is None:
            continue
        done = g.epochs >= RIALNS_BUDGET
        state = "" if done else " (still training)"
        versus = ("-" if g is base else compare(g, base).text()
                  if done and base is not None and base.epochs >= RIALNS_BUDGET
                  else "waits for both cells")
        lines.append(f"| {label} | {number(g.epochs)} | {mean_std(g.finals)} "
                     f"({per_seed(g.finals)}){state} | {g.solved()} of {g.n} "
                     f"| {g.reached(SOLVED)} of {g.n} | {versus} |")
    if unrun:
        lines += ["", "Not run (the sweep was stopped once today's defaults solved it): "
                  + ", ".join(unrun) + "."]
    return "\n".join(lines)


# --- Figure 4's cell (b) separated on Multi-Step (issue 40, item 4) --------------------------

#: the 2 x 2 at 20,000 epochs: (label, the curves' cell); the diagonal corners are
#: fig4_target.toml's 50,000-epoch runs cut at 20,000, the others fig4_cellb_2x2.toml's
MS2X2_CELLS = (("`--target-bn batch --pixel-scale 1` (cell a)", "tbnbatch_px1"),
               ("`--target-bn initial --pixel-scale 1`", "tbninitial_px1"),
               ("`--target-bn batch --pixel-scale 255`", "tbnbatch_px255"),
               ("`--target-bn initial --pixel-scale 255` (cell b)", "tbninitial_px255"))
MS2X2_BUDGET = 20000


def ms2x2_groups(results: Path) -> dict[tuple[str, str], Group | None]:
    """{(method, cell): the seeds cut at 20,000, or None where no curve is committed}."""
    out: dict[tuple[str, str], Group | None] = {}
    for _, cell in MS2X2_CELLS:
        for method in ("dial", "rial"):
            try:
                out[method, cell] = group(results, f"fig4t_multi-step_{method}_{cell}",
                                          MS2X2_BUDGET)
            except ClaimError:
                out[method, cell] = None
    return out


def ms2x2_block(results: Path) -> str:
    """The 2 x 2 table, then each setting's effect alone on RIAL and on DIAL (Welch)."""
    groups = ms2x2_groups(results)
    lines = ["| Multi-Step, today's defaults with | epochs (DIAL, RIAL) | DIAL final (per seed) "
             f"| RIAL final (per seed) | reach {LEVEL:g}: DIAL, RIAL "
             "| DIAL - RIAL (95 % CI; Welch) |",
             "|---|---|---|---|---|---|"]

    def done(g: Group | None) -> bool:
        return g is not None and g.epochs >= MS2X2_BUDGET

    def text(g: Group | None) -> tuple[str, str]:
        if g is None:
            return "-", "not started"
        state = "" if done(g) else " (still training)"
        return number(g.epochs), f"{mean_std(g.finals)} ({per_seed(g.finals)}){state}"

    for label, cell in MS2X2_CELLS:
        d, r = groups["dial", cell], groups["rial", cell]
        (de, dt), (re_, rt) = text(d), text(r)
        reach_text = ", ".join(f"{g.reached()} of {g.n}" if g else "-" for g in (d, r))
        versus = compare(d, r).text() if done(d) and done(r) else "waits for both"
        lines.append(f"| {label} | {de}, {re_} | {dt} | {rt} | {reach_text} | {versus} |")
    lines += ["", "| one setting alone, against cell (a) | DIAL: with - without (95 % CI; Welch) "
              "| RIAL: with - without (95 % CI; Welch) |", "|---|---|---|"]
    for label, cell in (("the original's target network (`--target-bn initial`)",
                         "tbninitial_px1"),
                        ("raw pixels (`--pixel-scale 255`)", "tbnbatch_px255")):
        row = [label]
        for method in ("dial", "rial"):
            a, b = groups[method, cell], groups[method, "tbnbatch_px1"]
            row.append(compare(a, b).text() if done(a) and done(b) else "waits for the cell")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


# --- the paper-order Multi-Step protocol, opened (issue 40, item 5) -------------------------


def ms_protocol_block(results: Path) -> str:
    """Each digit's word under ``--preset original`` and today's defaults (the shipped
    checkpoints, ``ms_protocol.csv`` of analysis/paper/ms_protocol.py), then per run the
    distinct words, the digits that share one, and how well the word names the digit."""
    table = read_table(results, "ms_protocol.csv")
    runs = list(dict.fromkeys(r["run"] for r in table))
    word = {(r["run"], r["agent"], r["digit"]): r for r in table}
    lines = ["| digit | " + " | ".join(f"{run}: agent 1 word (P(bit = 1) at t1..t4) | agent 2"
                                       for run in runs) + " |",
             "|---|" + "---|---|" * len(runs)]
    for digit in range(10):
        cells = []
        for run in runs:
            a1, a2 = word[run, "1", str(digit)], word[run, "2", str(digit)]
            cells += [f"`{a1['word']}` ({a1['p_bit1']})", f"`{a2['word']}`"]
        lines.append(f"| {digit} | " + " | ".join(cells) + " |")
    lines += ["", "| run | checkpoint (epoch) | distinct words of the ten digits (agent 1) "
              "| digits sharing a word | decoding in sample, held-out half, chance "
              "(agent 1; agent 2) |", "|---|---|---|---|---|"]
    for run in runs:
        mine = [r for r in table if r["run"] == run]
        first = [r for r in mine if r["agent"] == "1"]
        words: dict[str, list[str]] = {}
        for r in first:
            words.setdefault(r["word"], []).append(r["digit"])
        shared = ", ".join(" and ".join(ds) for ds in words.values() if len(ds) > 1) or "none"
        acc = "; ".join(f"{r['decoding']}, {r['held_out']}, {r['chance']}"
                        for r in (first[0], next(r for r in mine if r["agent"] == "2")))
        lines.append(f"| {run} | `{first[0]['checkpoint']}` ({number(int(first[0]['epoch']))}) "
                     f"| {len(words)} | {shared} | {acc} |")
    return "\n".join(lines)


# --- the page -----------------------------------------------------------------------------

BLOCKS: dict[str, Callable[[Path], str]] = {
    "claims": claims_block,
    "summary": summary_block,
    "fig4": fig4_block,
    "fig4-channels": channels_block,
    "switch4": switch4_block,
    "mpe": mpe_block,
    "rules": rules_block,
    "appc": appc_block,
    "cd8": cd8_block,
    "rialns": rialns_block,
    "teaching": teaching_block,
    "mpe-scratch": mpe_scratch_block,
    "ms2x2": ms2x2_block,
    "fig4-differences": differences_block,
    "switch5": switch5_block,
    "ms-protocol": ms_protocol_block,
}


def render(results: Path = RESULTS) -> dict[str, str]:
    """Every block, as the page holds it between its markers."""
    return {name: fn(results) for name, fn in BLOCKS.items()}


def markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def _pattern(name: str) -> re.Pattern:
    begin, end = markers(name)
    return re.compile(re.escape(begin) + r"\n.*?" + re.escape(end), re.DOTALL)


def holds(page: str, name: str) -> bool:
    """Whether ``page`` holds block ``name`` (once; twice is an error)."""
    begin, end = markers(name)
    found = len(_pattern(name).findall(page))
    if found > 1 or page.count(begin) != found:
        raise ClaimError(f"a page must hold at most one {begin} ... {end}")
    return found == 1


def splice(page: str, blocks: dict[str, str]) -> str:
    """``page`` with every block it holds replaced between its markers."""
    for name, text in blocks.items():
        if not holds(page, name):
            continue
        begin, end = markers(name)
        replacement = f"{begin}\n{text}\n{end}"
        page = _pattern(name).sub(lambda _, r=replacement: r, page)
    return page


def check(results: Path = RESULTS, page: Path | None = None) -> list[str]:
    """The diff between the pages (:data:`PAGES`, or ``page`` alone) and the blocks
    rendered from ``results`` (empty: they agree); with every page, a block that none of
    them holds is a difference too."""
    blocks = render(results)
    pages = PAGES if page is None else (page,)
    diff, held = [], set()
    for path in pages:
        text = path.read_text(encoding="utf-8")
        held |= {name for name in blocks if holds(text, name)}
        wanted = splice(text, blocks)
        diff += difflib.unified_diff(text.splitlines(), wanted.splitlines(), str(path),
                                     f"{path} rendered from {results}", lineterm="")
    if page is None:
        diff += [f"+ block {name}: on none of the pages" for name in blocks if name not in held]
    return diff


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="rewrite the blocks in the pages")
    mode.add_argument("--check", action="store_true",
                      help="exit 1 if a page differs from the rendered blocks")
    parser.add_argument("--results", type=Path, default=RESULTS, metavar="DIR",
                        help=f"the committed curves (default {RESULTS})")
    parser.add_argument("--page", type=Path, default=None, metavar="PATH",
                        help="one page (default: " + ", ".join(p.name for p in PAGES) + ")")
    args = parser.parse_args(argv)
    pages = PAGES if args.page is None else (args.page,)
    names = " and ".join(str(p) for p in pages)
    try:
        if args.check:
            diff = check(args.results, args.page)
            if diff:
                print("\n".join(diff))
                print(f"claims: {names} differs from the data; run "
                      "`python analysis/paper/claims.py --write`", file=sys.stderr)
                return 1
            print(f"claims: {names} agrees with {args.results}")
            return 0
        blocks = render(args.results)
        if args.write:
            for path in pages:
                text = path.read_text(encoding="utf-8")
                path.write_text(splice(text, blocks), encoding="utf-8")
                print(f"claims: wrote {sum(holds(text, n) for n in blocks)} blocks into {path}")
            return 0
    except ClaimError as err:
        print(f"claims: error: {err}", file=sys.stderr)
        return 2
    for name, text in blocks.items():
        begin, end = markers(name)
        print(f"{begin}\n{text}\n{end}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
