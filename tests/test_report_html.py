"""``protocolscope report``: one self-contained HTML page, rendered by a real browser."""

import base64
import io
import itertools
import re
import shutil
import subprocess

import numpy as np
import pytest

from protocolscope import TrainConfig, train
from protocolscope.cli import main
from protocolscope.episodes import Episodes
from protocolscope.reports.html_report import build_report, report_kind

IMG = re.compile(r"<img\b[^>]*\bsrc=\"([^\"]*)\"")
BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def _lewis_record() -> Episodes:
    """A speaker names shape then colour (symbols 0-3 and 4-7); the listener decodes both."""
    meanings = np.repeat(np.array(list(itertools.product(range(4), repeat=2))), 10, axis=0)
    shape, colour = meanings[:, 0], meanings[:, 1]
    return Episodes.speaker_listener(np.stack([shape, 4 + colour], axis=1),
                                     listener_actions=shape * 4 + colour,
                                     features={"shape": shape, "colour": colour},
                                     rewards=np.ones(len(shape)), vocab_size=8)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    cfg = TrainConfig(game="parity", method="dial", epochs=100, eval_every=25, eval_episodes=50)
    train(cfg, root / "run", snapshot_every=50, quiet=True)
    for seed in (0, 1):
        train(TrainConfig(game="parity", method="rial", epochs=50, eval_every=25,
                          eval_episodes=50, seed=seed), root / "sweep" / f"rial_s{seed}",
              quiet=True)
    _lewis_record().save(root / "lewis.npz")
    return root


def _check_page(page: str) -> list[bytes]:
    """Self-contained: no script, nothing from the network, every image a decodable PNG."""
    from matplotlib.image import imread

    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert "<script" not in page.lower()
    assert not re.search(r"(src|href)=\"(https?:)?//", page)
    sources = IMG.findall(page)
    assert sources and len(sources) == page.count("<img ")
    pngs = []
    for src in sources:
        assert src.startswith("data:image/png;base64,")
        png = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        pixels = imread(io.BytesIO(png), format="png")
        assert pixels.shape[0] > 20 and pixels.shape[1] > 20 and pixels.std() > 0
        pngs.append(png)
    return pngs


@pytest.mark.parametrize("kind,where,sections", [
    ("record", "lewis.npz", {"Record", "Learning curve", "Protocol", "Metrics", "Channel"}),
    ("run", "run", {"Run", "Learning curve", "Protocol", "Metrics", "Channel",
                    "Protocol over training"}),
    ("sweep", "sweep", {"Learning curves", "Runs and their protocols", "Protocols",
                        "Cross-play"}),
])
def test_report_of_each_kind(inputs, kind, where, sections):
    assert report_kind(inputs / where) == kind
    report = build_report(inputs / where, n_episodes=100, n_shuffles=5,
                          timeline_episodes=100)
    assert report.kind == kind and set(report.sections) == sections
    pngs = _check_page(report.html)
    assert len(pngs) == report.n_images
    if kind == "record":
        # the known protocol's metrics, with their baselines, are in the page
        assert "topographic_similarity" in report.html and "1.000" in report.html
        assert "No learning curve" in report.html
    if kind == "run":  # the game's own view: its tables are tables, not preformatted text
        view = report.html.split("<h3>The game's own view</h3>", 1)[1].split("<h3>", 1)[0]
        assert "<table>" in view and "<pre>" not in view
    if kind == "sweep":
        assert "rial_s0" in report.html and "rial_s1" in report.html
        assert "protocol(s)" in report.html
        assert 'alt="parity cross-play"' in report.html  # the heatmaps of the runs' game


def test_analyze_links_to_its_report(inputs, capsys):
    out = inputs / "analysis"
    assert main(["analyze", str(inputs / "run" / "checkpoint.pt"), "--out", str(out),
                 "--episodes", "100", "--no-causal"]) == 0
    printed = capsys.readouterr().out
    assert f"report: {out / 'report.html'}" in printed
    assert report_kind(out) == "analysis"
    page = (out / "report.html").read_text()
    _check_page(page)
    assert "Protocol (protocolscope analyze)" in page and "Learning curve" in page


def test_report_cli(inputs, tmp_path, capsys):
    out = tmp_path / "r.html"
    assert main(["report", str(inputs / "lewis.npz"), "--out", str(out), "--shuffles", "3"]) == 0
    assert "record report" in capsys.readouterr().out and out.read_text().count("<img ") >= 2
    assert main(["report", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "x.html")]) == 2
    assert "not a run, sweep or analysis directory" in capsys.readouterr().err


def test_compare_cli(inputs, capsys):
    assert main(["compare", str(inputs / "sweep" / "rial_s0"), str(inputs / "sweep" / "rial_s1"),
                 "--episodes", "100", "--json"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("protocol 1: rial_s0") and '"pairs"' in out
    assert "of 2 runs formed a protocol (shuffle drop > 0" in out and '"n_formed"' in out


_CHECK = """<script>
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  var out = document.createElement("div");
  out.id = "image-check";
  out.textContent = "images loaded: " + ok + " of " + imgs.length + "; page width " +
    document.documentElement.scrollWidth + " of " + window.innerWidth;
  document.body.appendChild(out);
});
</script>"""


def _browser() -> str | None:
    return next((path for path in map(shutil.which, BROWSERS) if path), None)


def _chromium(binary: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([binary, "--headless", "--disable-gpu", "--no-sandbox",
                           "--hide-scrollbars", *args], capture_output=True, text=True,
                          timeout=120, check=False)


def _loaded(binary: str, page: str, path) -> tuple[int, int]:
    """Images the browser decoded in ``page``: a copy with a check script appended (the
    report itself has none) is loaded in a 1,280-pixel window and its DOM dumped once the
    load event has run.  The page must fit the window's width (no table runs off it)."""
    path.write_text(page.replace("</body>", _CHECK + "</body>"))
    result = _chromium(binary, "--window-size=1280,2000", "--virtual-time-budget=15000",
                       "--dump-dom", path.as_uri())
    found = re.search(r"images loaded: (\d+) of (\d+); page width (\d+) of (\d+)",
                      result.stdout)
    assert found, f"no image check in the dumped DOM: {result.stderr[-500:]}"
    assert int(found.group(3)) <= int(found.group(4)), found.group(0)
    return int(found.group(1)), int(found.group(2))


def test_report_renders_in_a_headless_browser(inputs, tmp_path):
    binary = _browser()
    if binary is None:
        pytest.skip("no chromium binary (chromium, chromium-browser or google-chrome) on PATH; "
                    "install Debian's chromium to run the browser check")
    from matplotlib.image import imread

    report = build_report(inputs / "run", n_episodes=100, n_shuffles=5, timeline_episodes=100)
    page_path = tmp_path / "report.html"
    page_path.write_text(report.html)
    assert _loaded(binary, report.html, tmp_path / "check.html") == (report.n_images,) * 2
    # the check sees a broken image: one whose data is not a PNG is not loaded
    first = IMG.search(report.html).group(1)
    broken = report.html.replace(first, "data:image/png;base64,AAAA", 1)
    assert _loaded(binary, broken, tmp_path / "broken.html") == (report.n_images - 1,
                                                                 report.n_images)
    # a table wider than the window scrolls inside itself: the page keeps the window's width
    from protocolscope.reports.html_report import Section, render_page, table

    wide = render_page("wide", [Section("A wide table", table(
        [f"a long column name {k}" for k in range(40)], [[0.123456] * 40]))])
    assert _loaded(binary, wide, tmp_path / "wide.html") == (0, 0)
    shot = tmp_path / "shot.png"
    result = _chromium(binary, "--window-size=1200,2400", f"--screenshot={shot}",
                       page_path.as_uri())
    assert shot.is_file(), result.stderr[-500:]
    pixels = imread(shot)
    assert pixels.shape[:2] == (2400, 1200) and pixels.std() > 0.05
