"""docs/results.md and the committed curves agree: every generated block of the page is
what ``analysis/paper/claims.py`` renders from ``analysis/results/``, and a changed curve
makes the check fail."""

from __future__ import annotations

import csv
import importlib
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "analysis" / "paper"


@pytest.fixture
def claims(monkeypatch):
    monkeypatch.syspath_prepend(str(PAPER))
    return importlib.import_module("claims")


def _block(page: str, claims, name: str) -> str:
    begin, end = claims.markers(name)
    assert page.count(begin) == 1 and page.count(end) == 1, name
    return page.split(begin, 1)[1].split(end, 1)[0]


def test_the_pages_hold_what_the_data_gives(claims):
    pages = {path: path.read_text(encoding="utf-8") for path in claims.PAGES}
    for name, text in claims.render().items():
        holders = [path for path, page in pages.items() if claims.holds(page, name)]
        assert len(holders) == 1, f"block {name} is on {len(holders)} pages"
        assert _block(pages[holders[0]], claims, name) == f"\n{text}\n", (
            f"{holders[0].name}'s {name} block is stale: "
            "run `python analysis/paper/claims.py --write`")
    assert claims.check() == []
    assert claims.main(["--check"]) == 0


def _change_one_value(path: Path, field: str = "test_normalised", by: float = 0.1) -> None:
    with open(path, encoding="utf-8", newline="") as fh:
        reader = csv.DictReader(fh)
        fields, rows = reader.fieldnames, list(reader)
    rows[-1][field] = repr(float(rows[-1][field]) + by)
    with open(path, "w", encoding="utf-8", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)


@pytest.mark.parametrize("curve", ["switch3_rialns_s0.csv",  # claims and summary
                                   "fig4t_colour-digit_dial_presetoriginal_s1.csv"])  # fig4
def test_a_changed_curve_fails_the_check(claims, tmp_path, capsys, curve):
    results = tmp_path / "results"
    shutil.copytree(claims.RESULTS, results)
    assert claims.check(results) == []  # the copy agrees
    _change_one_value(results / curve)
    diff = claims.check(results)
    assert diff and any(line.startswith("+|") for line in diff)
    assert claims.main(["--check", "--results", str(results)]) == 1
    assert "differs from the data" in capsys.readouterr().err


def test_a_missing_curve_is_one_line(claims, tmp_path, capsys):
    results = tmp_path / "results"
    shutil.copytree(claims.RESULTS, results)
    for path in results.glob("switch3_rialns_s*.csv"):
        path.unlink()
    assert claims.main(["--check", "--results", str(results)]) == 2
    assert capsys.readouterr().err.strip().endswith("switch3_rialns_s*.csv")


def test_write_replaces_the_blocks_and_nothing_else(claims, tmp_path):
    page = claims.PAGE.read_text(encoding="utf-8")
    stale = page
    for name in claims.BLOCKS:
        if claims.holds(page, name):
            stale = stale.replace(_block(page, claims, name), "\nstale\n")
    path = tmp_path / "results.md"
    path.write_text(stale, encoding="utf-8")
    assert claims.check(page=path)
    assert claims.main(["--write", "--page", str(path)]) == 0
    assert path.read_text(encoding="utf-8") == page


def test_one_rule_for_medians(claims):
    never = claims.NEVER
    assert claims.median_epoch([300, 100, never]) == 300  # never: later than every other
    assert claims.median_epoch([100, never, never]) == never
    assert claims.median_epoch([100, 200, 300, never]) == 250
    assert claims.median_epoch([100, 200, never, never]) == never  # half never: "-"
    assert claims.epoch(never) == "-" and claims.epoch(14000.0) == "14,000"
    # the rule the page used to mix in, kept only to show the difference
    assert claims.median_reached([7500, never, never]) == 7500


def test_fig4_target_uses_the_same_rule(claims, monkeypatch, capsys):
    fig4_target = importlib.import_module("fig4_target")
    assert fig4_target.median_epoch is claims.median_epoch
    assert fig4_target.table(at=10000) == 0
    out = capsys.readouterr().out
    # issue 40: cell (b) DIAL at 10,000 epochs, one seed of three at 0.9, reads "-"
    row = next(line for line in out.splitlines()
               if line.startswith("| multi-step | dial | (b) "))
    assert row.endswith("| 1 of 3 | - |")
    b = claims.group(claims.RESULTS, "fig4t_multi-step_dial_tbninitial_px255", at=10000)
    assert b.reached() == 1 and b.median() == claims.NEVER
    a = claims.group(claims.RESULTS, "fig4t_multi-step_dial_tbnbatch_px1")
    assert a.median() == 18000  # and cell (a) DIAL at 50,000 epochs: 18,000


def test_final_is_the_mean_of_the_last_five_up_to_the_budget(claims, tmp_path):
    for seed, last in ((0, 10), (1, 8)):
        with open(tmp_path / f"toy_s{seed}.csv", "w", encoding="utf-8") as fh:
            fh.write("epoch,test_normalised\n")
            fh.writelines(f"{100 * k},{k / 10}\n" for k in range(1, last + 1))
    g = claims.group(tmp_path, "toy")
    assert g.epochs == 800 and g.n == 2  # the last epoch every seed reached
    assert g.finals == pytest.approx([0.6, 0.6])  # mean of 0.4 ... 0.8
    assert g.first(0.75) == [800, 800] and g.reached(0.9) == 0
    assert claims.group(tmp_path, "toy", at=500).finals == pytest.approx([0.3, 0.3])


def test_welch_interval_and_wording(claims):
    from scipy import stats

    a, b = [0.87, 0.03, 0.87], [0.13, 0.28, 0.21]
    c = claims.welch(a, b)
    ref = stats.ttest_ind(a, b, equal_var=False)
    assert c.t == pytest.approx(ref.statistic) and c.p == pytest.approx(ref.pvalue)
    assert c.low < c.diff < c.high and c.low < 0 < c.high
    assert c.text().endswith("not significant at 3 seeds)")
    decisive = claims.welch([0.90, 0.93, 0.92], [0.11, 0.11, 0.17])
    assert decisive.significant and "not significant" not in decisive.text()
    assert "8 and 3 seeds" in claims.welch([0.1] * 4 + [0.2] * 4, [0.5, 0.6, 0.7]).seeds()
    if hasattr(ref, "confidence_interval"):  # scipy >= 1.11
        lo, hi = ref.confidence_interval(0.95)
        assert (c.low, c.high) == pytest.approx((lo, hi))
    assert math.isnan(claims.welch([1.0, 1.0], [1.0, 1.0]).t)


def test_claims_reads_the_curves_without_torch():
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import claims; claims.render(); "
            "print([m for m in ('torch', 'protocolscope') if m in sys.modules])")
    done = subprocess.run([sys.executable, "-c", code, str(PAPER)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_a_block_on_no_page_fails_the_check(claims, tmp_path, monkeypatch):
    copies = []
    for path in claims.PAGES:
        copy = tmp_path / path.name
        copy.write_text(path.read_text(encoding="utf-8"), encoding="utf-8")
        copies.append(copy)
    monkeypatch.setattr(claims, "PAGES", tuple(copies))
    assert claims.check() == []
    beyond = copies[1].read_text(encoding="utf-8")
    begin, end = claims.markers("teaching")
    cut = beyond.split(begin)[0] + beyond.split(end)[1]
    copies[1].write_text(cut, encoding="utf-8")
    assert "+ block teaching: on none of the pages" in claims.check()
