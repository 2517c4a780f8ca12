"""Every analysis/ script runs on the committed results and writes every output it declares."""

import csv
import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ANALYSIS = Path(__file__).resolve().parent.parent / "analysis"
#: analysis/'s folders of scripts: the paper's figures and tables, benchmarks, tools
FOLDERS = ("paper", "bench", "tools")
#: the scripts that write a figure or a table, each declaring its OUTPUTS
SCRIPTS = ["fig3_switch.py", "fig4_mnist.py", "fig5_histograms.py", "appb_parity.py",
           "appc_channel.py", "appc_sigma_sweep.py", "bench_scaling.py", "colourdigit_dips.py",
           "channel_gap.py", "summary.py", "mnist_original.py", "trained_metrics.py",
           "target_diagnostic.py", "mnist_eval_channels.py", "fig4_target.py",
           "learning_rules.py"]
STDOUT_ONLY = ("summary.py", "trained_metrics.py", "target_diagnostic.py",
               "mnist_eval_channels.py", "fig4_target.py",
               "learning_rules.py")  # tables on stdout, no --out
#: fewer episodes than the scripts' defaults (1,000 and 2,000), to keep the test short
FAST_ARGS = {"target_diagnostic.py": ["--episodes", "50"],
             "mnist_eval_channels.py": ["--episodes", "50"]}


def script_path(name: str) -> Path:
    """analysis/FOLDER/NAME: each script lives in exactly one of :data:`FOLDERS`."""
    found = [ANALYSIS / folder / name for folder in FOLDERS if (ANALYSIS / folder / name).is_file()]
    assert len(found) == 1, (name, found)
    return found[0]


def _on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(ANALYSIS))  # common.py
    for folder in FOLDERS:
        monkeypatch.syspath_prepend(str(ANALYSIS / folder))


def _module(name, monkeypatch):
    _on_path(monkeypatch)
    return importlib.import_module(name.removesuffix(".py"))


def test_every_figure_script_is_listed_and_declares_its_outputs():
    writers = {p.name for p in ANALYSIS.glob("*/*.py")
               if p.name not in ("common.py", "export_run.py")
               and any(w in p.read_text() for w in ("savefig", "write_rows"))}
    assert writers <= set(SCRIPTS)
    for script in SCRIPTS:
        assert "\nOUTPUTS = " in script_path(script).read_text(), script


@pytest.mark.parametrize("script", sorted(p.name for p in ANALYSIS.glob("*/*.py")
                                           if p.name != "common.py"))
def test_every_analysis_script_imports(script, monkeypatch):
    # a script whose import breaks when the package moves is found here, not by its next
    # user (grid_estimate.py imported a function that had been renamed)
    _module(script, monkeypatch)


def test_ms_protocol_rereads_the_committed_codes(tmp_path):
    out = tmp_path / "ms_protocol.csv"
    done = subprocess.run([sys.executable, str(script_path("ms_protocol.py")), "--csv", str(out)],
                          cwd=ANALYSIS, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    with open(out, encoding="utf-8") as fh:
        fresh = list(csv.DictReader(fh))
    with open(ANALYSIS / "results" / "ms_protocol.csv", encoding="utf-8") as fh:
        committed = list(csv.DictReader(fh))
    assert [r["word"] for r in fresh] == [r["word"] for r in committed]
    for a, b in zip(fresh, committed, strict=True):  # another CPU's rounding: near, not equal
        np.testing.assert_allclose([float(v) for v in a["p_bit1"].split()],
                                   [float(v) for v in b["p_bit1"].split()], atol=0.02)


def test_grid_estimate_prints_the_grid_in_core_hours():
    done = subprocess.run([sys.executable, str(script_path("grid_estimate.py")), "--epochs", "1",
                           "--specs", "fig5_sigma"],
                          cwd=ANALYSIS, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "fig5_sigma: " in done.stdout and "core-hours" in done.stdout


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_writes_every_declared_output(script, tmp_path, monkeypatch):
    outputs = _module(script, monkeypatch).OUTPUTS
    args = [sys.executable, str(script_path(script))]
    if script not in STDOUT_ONLY:
        args += ["--out", str(tmp_path)]
    args += FAST_ARGS.get(script, [])
    done = subprocess.run(args, cwd=ANALYSIS, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "skipped" not in done.stderr
    for name in outputs:
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0, name
    assert outputs or done.stdout.strip()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(outputs)
    if script == "summary.py":
        assert "| configuration |" in done.stdout
    if script == "target_diagnostic.py":  # 3 targets x 4 flipped steps, both checkpoints
        for name in ("multistep_rial", "multistep_dial"):
            assert sum(line.startswith(f"| {name} |") for line in done.stdout.splitlines()) == 12
    if script == "fig4_target.py":
        assert "| multi-step | rial | (b) defaults + --target-bn initial" in done.stdout
    if script == "learning_rules.py":
        assert "| lewis | pg-textbook | 3 |" in done.stdout
    if script == "mnist_eval_channels.py":
        assert "| colourdigit_dial | colour-digit | dial |" in done.stdout
        assert "| multistep_rial | multi-step | rial |" in done.stdout


def test_a_missing_input_is_one_line_unless_allowed(tmp_path, monkeypatch, capsys):
    fig5 = _module("fig5_histograms.py", monkeypatch)
    import common

    monkeypatch.setattr(common, "TRAINED", tmp_path / "nothing")
    monkeypatch.setattr(sys, "argv", ["fig5_histograms.py", "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as exc:
        fig5.main()
    assert exc.value.code == 2
    assert capsys.readouterr().err.splitlines() == [
        "fig5_histograms: error: no trained/switch3_dial checkpoint for fig5_histograms.png "
        "(--allow-missing skips it)"]
    monkeypatch.setattr(sys, "argv", ["fig5_histograms.py", "--out", str(tmp_path),
                                      "--allow-missing"])
    fig5.main()
    err = capsys.readouterr().err.splitlines()
    assert err == [f"fig5_histograms: skipped fig5_histograms.png: no trained/{name} checkpoint"
                   for name in fig5.NAMES]
    assert not list(tmp_path.glob("*.png"))


def test_a_figure_with_one_of_its_inputs_missing_is_skipped_whole(tmp_path, monkeypatch,
                                                                  capsys):
    fig5 = _module("fig5_histograms.py", monkeypatch)
    appb = _module("appb_parity.py", monkeypatch)
    # never sampled or drawn: the figure is skipped before its inputs are read
    monkeypatch.setattr(fig5, "trained", lambda name: None if name == "switch3_dialsigma0"
                        else object())
    monkeypatch.setattr(appb, "load_results", lambda prefix: {"parity_dial": {0: {}}})
    for module, script in ((fig5, "fig5_histograms"), (appb, "appb_parity")):
        monkeypatch.setattr(sys, "argv", [f"{script}.py", "--out", str(tmp_path),
                                          "--allow-missing"])
        module.main()
    assert capsys.readouterr().err.splitlines() == [
        "fig5_histograms: skipped fig5_histograms.png: no trained/switch3_dialsigma0 "
        "checkpoint",
        "appb_parity: skipped appb_parity.png: no results/parity_rial_s*.csv curves"]
    assert not list(tmp_path.iterdir())


def test_summary_reach_prints_each_seeds_first_epoch(monkeypatch, capsys):
    _on_path(monkeypatch)
    import summary
    from common import first_epoch_reaching, load_results

    assert summary.main(["--reach", "0.6", "--prefix", "colourdigit_dial"]) == 0
    lines = capsys.readouterr().out.splitlines()
    seeds = load_results("colourdigit_dial_")["colourdigit_dial"]
    expected = " / ".join(f"{first_epoch_reaching(c, 0.6):.0f}" for c in seeds.values())
    row = next(line for line in lines if line.startswith("| colourdigit_dial |"))
    assert f"| {len(seeds)} | {expected} |" in row
    nocomm = summary.main(["--reach", "0.6", "--prefix", "colourdigit_nocomm"])
    assert nocomm == 0 and "| - / - / - | - |" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        summary.main(["--prefix", "no_such_game"])
    assert exc.value.code == 2


def test_summary_best_reports_the_evaluation_best_pt_holds(monkeypatch, capsys):
    """best.pt's row is the first best validation; its test figure is reported."""
    _on_path(monkeypatch)
    import numpy as np
    import summary
    from common import load_results

    seeds = load_results("switch3_dialpop_")["switch3_dialpop"]
    assert summary.main(["--best", "--prefix", "switch3_dialpop"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines()
               if line.startswith("| switch3_dialpop |"))
    for curve in seeds.values():
        k = next(i for i, v in enumerate(curve["valid_normalised"])
                 if v == np.max(curve["valid_normalised"]))
        assert (f"{curve['epoch'][k]:.0f} / {curve['valid_normalised'][k]:.3f} / "
                f"{curve['test_normalised'][k]:.3f}") in row
    with pytest.raises(SystemExit) as exc:  # curves from before validation existed
        summary.main(["--best", "--prefix", "switch4_dial_"])
    assert exc.value.code == 2


def test_summary_at_cuts_every_curve_first(monkeypatch, capsys):
    _on_path(monkeypatch)
    import summary
    from common import load_results

    seeds = load_results("switch4_dial_")["switch4_dial"]
    assert max(c["epoch"][-1] for c in seeds.values()) > 10000
    assert summary.main(["--prefix", "switch4_dial_", "--at", "10000"]) == 0
    out = capsys.readouterr().out
    assert f"| switch4_dial | {len(seeds)} | 10000 |" in out and "longer" not in out
    with pytest.raises(SystemExit) as exc:
        summary.main(["--prefix", "switch4_dial_", "--at", "10"])
    assert exc.value.code == 2


def test_bench_alternatives_runs_one_variant():
    done = subprocess.run([sys.executable, str(script_path("bench_alternatives.py")),
                           "--variants", "unprepared", "fused_gates", "--epochs", "1",
                           "--rounds", "1"],
                          cwd=ANALYSIS, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    for variant in ("eager", "unprepared", "fused_gates"):
        assert f"{variant}:" in done.stdout


def test_bench_plain_and_bench_compiled_print_their_ratios():
    done = subprocess.run([sys.executable, str(script_path("bench_plain.py")), "--epochs", "1",
                           "--rounds", "1", "--members", "2"],
                          cwd=ANALYSIS, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "against the plain nn.GRU baseline" in done.stdout
    done = subprocess.run([sys.executable, str(script_path("bench_compiled.py")), "--epochs", "1",
                           "--rounds", "1", "--members", "0", "--backend", "aot_eager"],
                          cwd=ANALYSIS, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    for text in ("compile, compiled S=1", "compiled against the plain nn.GRU baseline",
                 "the FLOP bound"):
        assert text in done.stdout


def test_compiled_levers_prints_each_lever_against_default():
    done = subprocess.run([sys.executable, str(script_path("compiled_levers.py")), "--epochs",
                           "1", "--rounds", "1", "--members", "0", "--lever", "cpp_wrapper",
                           "--lever", "bias_after_bmm", "--backend", "aot_eager"],
                          cwd=ANALYSIS, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    for text in ("compile cpp_wrapper S=1", "within tolerance of eager: True",
                 "cpp_wrapper against default, S=1", "the plain baseline",
                 "bias_after_bmm against cpp_wrapper (today's --compile), S=1"):
        assert text in done.stdout


def test_export_run_writes_curve_checkpoint_and_every_command(tmp_path, monkeypatch, capsys):
    from protocolscope import TrainConfig, load_checkpoint, train

    _on_path(monkeypatch)
    import export_run

    monkeypatch.setattr(export_run, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(export_run, "TRAINED", tmp_path / "trained")
    cfg = TrainConfig(game="parity", hidden=8, epochs=20, eval_every=10, eval_episodes=20)
    run = tmp_path / "run"
    train(TrainConfig(**{**cfg.to_dict(), "epochs": 10}), run, quiet=True)
    train(cfg, run, resume=True, quiet=True)
    assert export_run.main([str(run), "tiny"]) == 0
    assert (tmp_path / "results" / "tiny_s0.csv").read_text() == (run / "metrics.csv").read_text()
    assert load_checkpoint(tmp_path / "trained" / "tiny" / "checkpoint.pt").epoch == 20
    assert (load_checkpoint(tmp_path / "trained" / "tiny" / "best.pt").epoch
            == load_checkpoint(run / "best.pt").epoch)
    commands = (tmp_path / "trained" / "tiny" / "command.txt").read_text().splitlines()
    assert len(commands) == 2 and all(c.split()[0] == "protocolscope" for c in commands)
    assert export_run.main([str(tmp_path / "nowhere"), "x"]) == 2
    assert "export_run: error:" in capsys.readouterr().err


def test_sigma_sweep_evaluates_cell_runs(tmp_path, monkeypatch):
    from protocolscope import TrainConfig, train

    _on_path(monkeypatch)
    import appc_sigma_sweep as sweep
    import common

    runs = tmp_path / "runs"
    cfg = TrainConfig(game="multi-step", n_steps=2, method="dial",
                      hidden=8, sigma=1.0, epochs=4, eval_every=4, eval_episodes=10)
    train(cfg, runs / "appc_steps2_sigma1_s0", quiet=True)
    train(cfg, runs / "not_a_cell_s0", quiet=True)
    rows = sweep.evaluate_runs(runs, episodes=16)
    assert [r["run"] for r in rows] == ["appc_steps2_sigma1_s0"]
    assert (rows[0]["steps"], rows[0]["sigma"], rows[0]["epoch"]) == (2, 1.0, 4)
    assert all(0.0 <= rows[0][k] <= 1.0 for k in ("train_discrete", "train_noisy",
                                                  "test_discrete"))
    common.write_rows(tmp_path / "final.csv", sweep.EVAL_FIELDS, rows)
    ratios = sweep.read_final_eval(tmp_path / "final.csv")
    assert list(ratios) == [(2, 1.0)] and len(ratios[(2, 1.0)]) == 1


def test_channel_gap_measures_finished_dial_runs(tmp_path, monkeypatch):
    from protocolscope import TrainConfig, train
    from protocolscope.errors import ProtocolscopeError

    _on_path(monkeypatch)
    import channel_gap
    import common

    runs = tmp_path / "runs"
    tiny = dict(game="parity", hidden=8, epochs=4, eval_every=4, eval_episodes=10)
    train(TrainConfig(method="dial", **tiny), runs / "dial_s0", quiet=True)
    train(TrainConfig(method="rial", **tiny), runs / "rial_s0", quiet=True)
    rows = channel_gap.evaluate_runs(runs, episodes=16)
    assert [r["run"] for r in rows] == ["dial_s0"]
    assert 0.0 <= rows[0]["near_threshold"] <= 1.0
    assert all(-1.0 <= rows[0][k] <= 1.0 for k in ("discrete", "noisy"))
    common.write_rows(tmp_path / "gap.csv", channel_gap.FIELDS, rows)
    assert channel_gap.read_rows(tmp_path / "gap.csv")[0]["run"] == "dial_s0"
    with pytest.raises(ProtocolscopeError, match="no finished DIAL run"):
        channel_gap.evaluate_runs(runs / "rial_s0", episodes=16)
    done = subprocess.run([sys.executable, str(script_path("channel_gap.py")), "--evaluate",
                           str(runs / "rial_s0")], cwd=ANALYSIS, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [
        f"channel_gap: error: {runs / 'rial_s0'}: no finished DIAL run (*/checkpoint.pt)"]


def test_colourdigit_dips_measures_every_snapshot(tmp_path, monkeypatch):
    from protocolscope import TrainConfig, train
    from protocolscope.errors import ProtocolscopeError

    _on_path(monkeypatch)
    import colourdigit_dips
    import common

    cfg = TrainConfig(game="colour-digit", method="dial", hidden=8, epochs=4, eval_every=2,
                      eval_episodes=10)
    train(cfg, tmp_path / "run", snapshot_every=2, quiet=True)
    rows = colourdigit_dips.evaluate_snapshots(tmp_path / "run", episodes=16)
    assert [r["epoch"] for r in rows] == [2, 4]
    assert all(-1.0 <= r[k] <= 1.5 for r in rows for k in colourdigit_dips.FIELDS[1:7])
    common.write_rows(tmp_path / "dips.csv", colourdigit_dips.FIELDS, rows)
    assert (tmp_path / "dips.csv").read_text().splitlines()[0] == ",".join(
        colourdigit_dips.FIELDS)
    other = TrainConfig(game="parity", hidden=8, epochs=2, eval_every=2, eval_episodes=10)
    train(other, tmp_path / "parity", snapshot_every=2, quiet=True)
    with pytest.raises(ProtocolscopeError, match="not colour-digit/dial"):
        colourdigit_dips.evaluate_snapshots(tmp_path / "parity", episodes=16)
    with pytest.raises(ProtocolscopeError, match="no snapshots"):
        colourdigit_dips.evaluate_snapshots(tmp_path, episodes=16)


def _curve(epochs, values):
    epochs = np.asarray(epochs, dtype=float)
    return {"epoch": epochs, "test_normalised": np.asarray(values, dtype=float),
            "wall_s": epochs / 10}


def test_summarise_compares_seeds_at_their_common_budget(monkeypatch):
    _on_path(monkeypatch)
    from common import common_budget, new_figure, plot_band, summarise

    short = _curve([100, 200, 300], [0.2, 0.5, 0.9])
    resumed = _curve([100, 200, 300, 400, 500], [0.4, 0.7, 0.7, 1.0, 1.0])
    seeds = {0: resumed, 1: short}
    assert common_budget(seeds) == 300
    s = summarise(seeds, last=1)
    assert s["epochs"] == 300
    assert s["final_mean"] == pytest.approx((0.9 + 0.7) / 2)
    assert s["epochs_to_0.95"] != s["epochs_to_0.95"]  # nan: neither seed did by epoch 300
    assert s["seeds_to_0.95"] == 0 and s["seeds_to_0.9"] == 1
    assert s["epochs_to_0.9"] != s["epochs_to_0.9"]  # one seed of two: the median is "never"
    assert summarise({0: resumed}, last=1)["epochs_to_0.95"] == 400
    three = {0: resumed, 1: short, 2: _curve([100, 200, 300], [0.95, 1.0, 1.0])}
    assert summarise(three, last=1)["epochs_to_0.9"] == 300  # median of 100, 300, never
    fig, (ax,) = new_figure()
    plot_band(ax, seeds, "DIAL")
    band, tail = ax.lines
    assert list(band.get_xdata()) == [100, 200, 300]
    assert list(tail.get_xdata()) == [300, 400, 500]
    assert list(tail.get_ydata()) == [0.7, 1.0, 1.0]


def test_mnist_original_table_has_every_cell(tmp_path):
    done = subprocess.run([sys.executable, str(script_path("mnist_original.py")), "--out",
                           str(tmp_path)], cwd=ANALYSIS, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    for cell in ("today's defaults", "--preset original", "--optimizer graves",
                 "--bn-eval batch", "--message-relu"):
        assert done.stdout.count(cell) >= 2, cell  # DIAL and RIAL rows
    assert (tmp_path / "mnist_original.png").exists()
    bad = subprocess.run([sys.executable, str(script_path("mnist_original.py")), "--collect",
                          str(tmp_path / "nowhere")], cwd=ANALYSIS, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "is not a directory" in bad.stderr


def test_graves_steps_are_smaller_on_real_gradients():
    done = subprocess.run([sys.executable, str(script_path("graves_steps.py")), "--epochs", "3",
                           "--game", "parity"], cwd=ANALYSIS, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    ratio = float(done.stdout.strip().splitlines()[-1].split("|")[3])
    assert ratio < 0.1


def test_the_readme_lists_every_script():
    readme = (ANALYSIS / "README.md").read_text()
    assert sorted(p.name for p in ANALYSIS.glob("*.py")) == ["common.py"]  # scripts: folders
    for path in sorted(ANALYSIS.glob("*/*.py")):
        name = f"{path.parent.name}/{path.name}"
        assert path.parent.name in FOLDERS, name
        assert f"`{name}`" in readme, f"{name} is missing from analysis/README.md"


def test_a_curve_with_only_a_header_is_left_out(tmp_path, monkeypatch):
    """A run collected before its first evaluation (a sweep still running) has a
    metrics.csv of one header line; the scripts read past it instead of failing."""
    _on_path(monkeypatch)
    import common

    from protocolscope.runs.rundir import METRICS_FIELDS

    monkeypatch.setattr(common, "RESULTS", tmp_path)
    (tmp_path / "game_dial_s0.csv").write_text(",".join(METRICS_FIELDS) + "\n")
    (tmp_path / "game_dial_s1.csv").write_text(
        ",".join(METRICS_FIELDS) + "\n" + "10,1,0.5,0.5,0.25,1,,\n")
    found = common.load_results("game_")
    assert list(found) == ["game_dial"] and list(found["game_dial"]) == [1]


def test_mpe_results_evaluates_checkpoints_and_what_their_words_are_worth(monkeypatch,
                                                                           capsys):
    pytest.importorskip("mpe2", reason="pip install 'protocolscope[mpe]'")
    from protocolscope import evaluate, load_checkpoint

    results = _module("mpe_results.py", monkeypatch)
    trained = ANALYSIS.parent / "trained"
    scripted = trained / "mpe_speaker_listener_scripted" / "checkpoint.pt"
    silent = trained / "mpe_speaker_listener_nocomm" / "checkpoint.pt"
    results.evaluate_checkpoints([scripted, silent], episodes=20, code_episodes=30)
    out = capsys.readouterr().out.splitlines()
    expected = evaluate(load_checkpoint(scripted), episodes=20, seed=11)["normalised_reward"]
    assert out[0].startswith(f"{scripted} (epoch 1000): {expected:+.3f}, words shuffled: drop")
    bits = float(out[0].split("; ")[1].split(" bits about goal")[0])
    assert bits > 1.0  # the scripted speaker names the goal: about log2(3) = 1.58 bits
    assert "activation gap" in out[0]
    assert "drop" not in out[2]  # NoComm hears nothing: no ablation
    assert results.checkpoints_at(trained / "mpe_speaker_listener_scr*") == [scripted]
    with pytest.raises(SystemExit, match="no checkpoint at"):
        results.evaluate_checkpoints([trained / "no_such_run"], episodes=20)


def test_mpe_results_collects_a_sweep_a_one_method_sweep_and_a_population(tmp_path,
                                                                          monkeypatch):
    results = _module("mpe_results.py", monkeypatch)
    monkeypatch.setattr(results, "RESULTS", tmp_path / "results")
    (tmp_path / "results").mkdir()
    for run, text in [("sweep/method=dial,seed=0", "a"), ("pop/seed-1", "b"),
                      ("one/method=nocomm,seed=2", "c"), ("two/seed=0", "d"),
                      ("two/seed-0", "e")]:
        (tmp_path / run).mkdir(parents=True)
        (tmp_path / run / "metrics.csv").write_text(text)
    results.collect(tmp_path / "sweep", "mpe-reference")
    results.collect(tmp_path / "pop", "mpe-reference", "dialtwostage")
    results.collect(tmp_path / "one", "mpe-reference", "nocommlong")
    got = {p.name: p.read_text() for p in (tmp_path / "results").iterdir()}
    assert got == {"mpe_reference_dial_s0.csv": "a", "mpe_reference_dialtwostage_s1.csv": "b",
                   "mpe_reference_nocommlong_s2.csv": "c"}
    with pytest.raises(SystemExit, match="several runs of seed 0"):
        results.collect(tmp_path / "two", "mpe-reference", "dialwarm")


def test_save_inprogress_keeps_unfinished_runs_and_every_curve(tmp_path, monkeypatch):
    _on_path(monkeypatch)
    import importlib
    import json
    import shutil

    from protocolscope import TrainConfig, train

    save_inprogress = importlib.import_module("save_inprogress")
    sweep = tmp_path / "sweep"
    cfg = TrainConfig(game="parity", hidden=8, epochs=10, eval_every=5, eval_episodes=10)
    train(cfg, sweep / "done_s0", quiet=True)
    shutil.copytree(sweep / "done_s0", sweep / "going_s0")
    config = json.loads((sweep / "going_s0" / "config.json").read_text())
    config["epochs"] = 40  # as a run that has 30 epochs to go
    (sweep / "going_s0" / "config.json").write_text(json.dumps(config))
    (sweep / "spec.toml").write_text("[base]\ngame = 'parity'\n")
    monkeypatch.setattr(save_inprogress, "INPROGRESS", tmp_path / "inprogress")
    monkeypatch.setattr(save_inprogress, "RESULTS", tmp_path / "results")
    (tmp_path / "results").mkdir()
    assert save_inprogress.save(sweep) == (2, 1)
    kept = tmp_path / "inprogress" / "sweep"
    assert sorted(p.name for p in kept.iterdir()) == ["going_s0", "spec.toml"]
    assert sorted(p.name for p in (kept / "going_s0").iterdir()) == [
        "best.pt", "checkpoint.pt", "config.json", "metrics.csv", "run.json"]
    assert sorted(p.name for p in (tmp_path / "results").iterdir()) == ["done_s0.csv",
                                                                        "going_s0.csv"]


def test_the_switch_table_protocols_score_as_counted(monkeypatch):
    # two tables whose reward is known on the same episodes: the n = 3 relay "lit = two or
    # more have visited", told by a first-time visitor who finds it lit, is the oracle; "tell
    # on the last day" earns +1 where all visited by then and -1 elsewhere
    m = _module("switch_table_protocol.py", monkeypatch)
    room, steps = m.rooms(3, 4000, 7)
    all_in = np.array([len(set(r)) == 3 for r in room])
    relay = np.zeros(m.n_states(steps), np.int64)
    last = relay.copy()
    for t in range(steps):
        for v in range(m.VISITS):
            relay[(t * 2 + 0) * m.VISITS + v] = int(v == 0 and t > 0)
            relay[(t * 2 + 1) * m.VISITS + v] = 2 if v == 0 else 1
            for b in (0, 1):
                last[(t * 2 + b) * m.VISITS + v] = 2 * (t == steps - 1)
    np.testing.assert_array_equal(m.play(relay, room, 3), all_in.astype(float))
    np.testing.assert_array_equal(m.play(last, room, 3), np.where(all_in, 1.0, -1.0))
    _, score = m.search(room[:300], 3, last, np.random.default_rng(0))
    assert score >= m.play(last, room[:300], 3).mean()


def _fake_ippo(path: Path, drop: int | None = None) -> Path:
    """A file that holds each text :data:`jaxmarl_ippo.PATCHES` edits, once (but ``drop``)."""
    import jaxmarl_ippo

    parts = [old for i, (_, old, _) in enumerate(jaxmarl_ippo.PATCHES) if i != drop]
    path.write_text("# not JaxMARL's code: the patched places only\n" + "\n".join(parts))
    return path


def test_jaxmarl_patch_applies_each_edit_once_and_refuses_another_file(tmp_path, monkeypatch):
    _on_path(monkeypatch)
    import jaxmarl_ippo

    text, done = jaxmarl_ippo.patched_source(_fake_ippo(tmp_path / "ippo_ff_mpe.py"))
    assert done == [what for what, _, _ in jaxmarl_ippo.PATCHES]
    for _, _, new in jaxmarl_ippo.PATCHES:
        assert new in text
    assert "io_callback" not in text and "pad(x[a], max_dim)" in text
    with pytest.raises(SystemExit, match="matches 0 times, not once"):
        jaxmarl_ippo.patched_source(_fake_ippo(tmp_path / "other.py", drop=2))
    with pytest.raises(SystemExit, match="cannot read --ippo"):
        jaxmarl_ippo.patched_source(tmp_path / "missing.py")


def test_jaxmarl_reads_the_controller_of_protocolscope(monkeypatch):
    _on_path(monkeypatch)
    import jaxmarl_ippo

    from protocolscope.games import mpe

    assert jaxmarl_ippo.controller_constants() == {"LEAD": mpe.LEAD, "DEADBAND": mpe.DEADBAND}


def test_jaxmarl_run_is_skipped_in_one_line_without_jaxmarl(tmp_path, monkeypatch, capsys):
    _on_path(monkeypatch)
    import importlib.util

    import jaxmarl_ippo

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "jaxmarl" else real(name, *a))
    code = jaxmarl_ippo.main(["run", "--ippo", str(tmp_path / "x.py"), "--out",
                              str(tmp_path / "out")])
    assert code == 0 and capsys.readouterr().out.startswith("jaxmarl_ippo: skipped:")
    assert not (tmp_path / "out").exists()


def test_jaxmarl_collect_computes_the_table_columns(tmp_path, monkeypatch):
    # a reference task whose speakers name their partner's goal at every step: the heard
    # words carry all the goal's entropy; the returns are set by hand, so normalised and
    # drop are known
    import json

    _on_path(monkeypatch)
    import jaxmarl_ippo

    rng = np.random.default_rng(0)
    goal = rng.integers(0, 3, (300, 2))
    words = np.zeros((300, 25, 2), dtype=np.int64)
    words[:, :, 0], words[:, :, 1] = goal[:, 1:2], goal[:, 0:1]  # each says the other's goal
    greedy = np.full(1000, -10.0)
    greedy[:500] = -12.0  # mean -11
    shuffled = greedy - rng.uniform(1.0, 2.0, 1000)
    out = tmp_path / "run"
    out.mkdir()
    np.savez(out / "mpe-reference_s4.npz", greedy_return=greedy, shuffled_return=shuffled,
             low_return=np.full(1000, -17.0), high_return=np.full(1000, -9.0),
             sampled_words=words, sampled_goal=goal, sampled_rewards=np.zeros((300, 25)),
             train_curve=np.zeros(3))
    (out / "run.json").write_text(json.dumps({"seeds": [4], "games": {"mpe-reference": {
        "updates": 7, "env_steps": 14336, "wall_s": 2.0, "reference_low": -17.0,
        "reference_high": -9.0}}}))
    table = tmp_path / "mpe_scratch.csv"
    assert jaxmarl_ippo.main(["collect", str(out), "--table", str(table)]) == 0
    with open(table, encoding="utf-8") as fh:
        (row,) = list(csv.DictReader(fh))
    assert row["run"] == "jaxmarl_ippo_mpe-reference_s4" and row["epochs"] == "7"
    assert float(row["normalised"]) == pytest.approx((-11.0 + 17.0) / 8.0)
    assert float(row["drop"]) == pytest.approx((greedy - shuffled).mean() / 8.0)
    p = np.bincount(goal[:, 1]) / 300  # agent 0, the first sender heard, says goal[:, 1]
    assert float(row["bits"]) == pytest.approx(-(p * np.log2(p)).sum())  # all it could carry
    assert float(row["bits_baseline"]) < 0.01
    assert row["formed"] == "yes" and float(row["env_steps_per_s"]) == pytest.approx(7168.0)
