"""Sweeps (local pool and Ray), skipping and resuming, failures, plots and TensorBoard."""

import csv
import dataclasses
import json
import re
import sys
from pathlib import Path

import pytest

from protocolscope import TrainConfig, load_checkpoint, train
from protocolscope.analysis.causal import protocol_formed
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.sweep import RunTask, group_populations, load_spec, run_one, run_sweep

ROOT = Path(__file__).resolve().parents[1]
TINY = """
[base]
game = "parity"
hidden = 8
epochs = 20
eval_every = 10
eval_episodes = 20
"""
SPEC = TINY + """
[grid]
method = ["dial", "rial"]
seed = [0, 1]
"""
NAMES = ["method=dial,seed=0", "method=dial,seed=1", "method=rial,seed=0", "method=rial,seed=1"]
#: the shipped reproduction specs and their run counts
SHIPPED = {"fig3a_switch3.toml": 18, "fig3b_switch4.toml": 16, "fig4a_multistep.toml": 15,
           "fig4b_colourdigit.toml": 17, "fig5_sigma.toml": 6, "appc_sigma_sweep.toml": 20,
           "mnist_original_multistep.toml": 24, "mnist_original_colourdigit.toml": 24,
           "fig3b_switch4_50k.toml": 6, "fig4_target.toml": 24, "fig4_presets.toml": 24,
           "learning_rules.toml": 48, "mpe_speaker_listener.toml": 9, "mpe_reference.toml": 9,
           "mpe_speaker_listener_scripted.toml": 3, "mpe_speaker_listener_b16.toml": 6,
           "mpe_speaker_listener_scripted_b16.toml": 3,
           "fig4_target_compiled.toml": 18, "fig4_differences.toml": 24,
           "fig4_colourdigit_8seeds.toml": 48, "switch5.toml": 6,
           "switch3_rialns_original.toml": 88, "fig4_cellb_2x2.toml": 12,
           "learning_rules_ppo.toml": 36, "mpe_scratch_speaker_listener.toml": 18,
           "mpe_scratch_reference.toml": 18, "lewis_baselines.toml": 6,
           "lewis_ppo_words_entropy.toml": 3, "lewis4_ppo_words_entropy.toml": 3,
           "mpe_scratch_scripted.toml": 3, "mpe_scratch_long_speaker_listener.toml": 3,
           "mpe_scratch_long_speaker_listener_nocomm.toml": 3,
           "mpe_scratch_long_speaker_listener_expected.toml": 3,
           "mpe_scratch_long_reference_central.toml": 3,
           "mpe_scratch_long_reference_nocomm.toml": 3,
           "mpe_scratch_long_reference_expected.toml": 3,
           "mpe_scratch_10m_reference_expected.toml": 3,
           "mpe_scratch_10m_reference_nocomm.toml": 3,
           "mpe_scratch_scripted_reference.toml": 6,
           "mpe_scratch_scripted_reference_adam.toml": 6,
           "mpe_scratch_scripted_reference_long.toml": 3,
           "switch5_grow.toml": 3, "switch5_eps.toml": 3, "colourdigit_symbols.toml": 9,
           "multistep_original_ship.toml": 2,
           "fig4_differences_rest.toml": 12}


def _summary(path):
    with open(path, encoding="utf-8") as fh:
        return {row["run"]: row for row in csv.DictReader(fh)}


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return str(path)


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The 4-run sweep on 2 local workers; one run was interrupted at epoch 10 beforehand."""
    root = tmp_path_factory.mktemp("sweep")
    spec = _write(root / "spec.toml", SPEC)
    out = root / "out"
    train(TrainConfig(game="parity", method="dial", hidden=8, epochs=10, eval_every=10,
                      eval_episodes=20, seed=0), out / NAMES[0], quiet=True)
    code = main(["sweep", spec, "--out", str(out), "--workers", "2", "--quiet"])
    return spec, out, code


def test_local_sweep_trains_every_run_and_resumes_the_interrupted_one(local_sweep):
    _, out, code = local_sweep
    assert code == 0
    rows = _summary(out / "summary.csv")
    assert list(rows) == NAMES
    assert list(next(iter(rows.values()))) == [
        "run", "method", "seed", "status", "final_epoch", "final_test_normalised",
        "best_test_normalised", "best_pt_epoch", "best_pt_test_normalised", "formed",
        "formed_drop", "formed_p", "wall_s", "error"]
    for name, row in rows.items():
        assert (row["status"], row["final_epoch"], row["error"]) == ("done", "20", "")
        assert float(row["best_test_normalised"]) >= float(row["final_test_normalised"])
        assert load_checkpoint(out / name / "checkpoint.pt").epoch == 20
        # best.pt's epoch and the test figure it reports, from the first best validation
        metrics = list(csv.DictReader((out / name / "metrics.csv").open()))
        best = max(metrics, key=lambda r: float(r["valid_normalised"]))
        assert row["best_pt_epoch"] == best["epoch"]
        assert load_checkpoint(out / name / "best.pt").epoch == int(best["epoch"])
        assert float(row["best_pt_test_normalised"]) == pytest.approx(
            float(best["test_normalised"]), rel=1e-5)
        # formed: the shuffle test of the final checkpoint, on the run's eval_episodes
        test = protocol_formed(load_checkpoint(out / name / "checkpoint.pt"), n_episodes=20)
        assert row["formed"] == ("yes" if test.formed else "no")
        assert float(row["formed_drop"]) == pytest.approx(test.drop, rel=1e-5, abs=1e-9)
    assert json.loads((out / NAMES[0] / "run.json").read_text())["resumed_from_epoch"] == 10
    assert json.loads((out / NAMES[1] / "run.json").read_text())["resumed_from_epoch"] is None


def test_rerun_skips_finished_runs(local_sweep, capsys):
    spec, out, _ = local_sweep
    before = {n: (out / n / "checkpoint.pt").stat().st_mtime_ns for n in NAMES}
    assert main(["sweep", spec, "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "4 finished (skipped), 0 to resume, 0 to start" in captured.err
    assert "0 done, 4 skipped, 0 failed" in captured.out
    rows = _summary(out / "summary.csv")
    assert {r["status"] for r in rows.values()} == {"skipped"}
    assert all(r["final_epoch"] == "20" for r in rows.values())
    assert before == {n: (out / n / "checkpoint.pt").stat().st_mtime_ns for n in NAMES}


def test_failing_run_is_reported_and_the_others_finish(tmp_path, capsys):
    spec = _write(tmp_path / "fail.toml", 'name = "{game}_s{seed}"\n' + TINY + f"""
[grid]
seed = [0, 1]
[[include]]
game = "multi-step"
mnist_dir = "{tmp_path / 'nowhere'}"
""")
    out = tmp_path / "out"
    # a run directory that holds another config's run is reported, never replaced
    train(TrainConfig(game="parity", hidden=16, epochs=10, eval_every=10, eval_episodes=20,
                      seed=1), out / "parity_s1", quiet=True)
    assert main(["sweep", spec, "--out", str(out), "--workers", "2", "--quiet"]) == 1
    captured = capsys.readouterr()
    assert "FAILED multi-step_s0: MNIST directory" in captured.err
    assert "1 done, 0 skipped, 2 failed" in captured.out
    rows = _summary(out / "summary.csv")
    assert [r["status"] for r in rows.values()] == ["done", "failed", "failed"]
    assert rows["multi-step_s0"]["error"].endswith("nowhere does not exist")
    assert "holds a run with a different config (hidden: saved 16, spec 8)" in rows[
        "parity_s1"]["error"]
    assert rows["parity_s1"]["final_epoch"] == "10"
    assert load_checkpoint(out / "parity_s1" / "checkpoint.pt").config.hidden == 16
    assert "Traceback" in (out / "multi-step_s0" / "error.txt").read_text()


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_backend(ray_instance, tmp_path):
    spec = _write(tmp_path / "spec.toml", SPEC)
    result = run_sweep(spec, tmp_path / "out", backend="ray", quiet=True)
    assert [r["run"] for r in result.rows] == NAMES
    assert [r["status"] for r in result.rows] == ["done"] * 4
    assert ray_instance.is_initialized()  # a caller's Ray instance is left running
    again = run_sweep(spec, tmp_path / "out", backend="ray", quiet=True)
    assert [r["status"] for r in again.rows] == ["skipped"] * 4


def test_ray_missing_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    spec = _write(tmp_path / "spec.toml", SPEC)
    assert main(["sweep", spec, "--out", str(tmp_path / "out"), "--backend", "ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ('protocolscope: error: the ray backend needs Ray: '
                   'pip install "protocolscope[ray]"')
    assert not (tmp_path / "out").exists()


BAD_SPECS = [
    ("top-level", "workers = 3\n" + SPEC, "unknown key 'workers' (a sweep spec has"),
    ("grid", TINY + "[grid]\nhiden = [8]\n", "unknown key 'hiden' in [grid]"),
    ("base", SPEC.replace("hidden = 8", "hidden = 8\nlearning_rate = 0.1"),
     "unknown key 'learning_rate' in [base]"),
    ("exclude", SPEC + "[[exclude]]\nmetod = 'rial'\n", "unknown key 'metod' in [[exclude]] #1"),
    ("not-a-list", TINY + "[grid]\nseed = 0\n", "[grid] seed must be a non-empty list"),
    ("wrong-type", TINY + "[grid]\nseed = ['a']\n", "[grid] seed must be an integer, got 'a'"),
    ("invalid-run", TINY + "[grid]\nepsilon = [0.1, 2.0]\n",
     "run 'epsilon=2': epsilon must be in [0, 1], got 2.0"),
    ("exclude-nothing", SPEC + "[[exclude]]\nmethod = 'nocomm'\n",
     "[[exclude]] #1 matches no run"),
    ("same-name", 'name = "{method}"\n' + SPEC, "two runs share the directory name 'dial'"),
    ("bad-toml", "[base\n", "not a valid TOML file"),
]


@pytest.mark.parametrize("case,text,fragment", BAD_SPECS, ids=[c[0] for c in BAD_SPECS])
def test_bad_spec_is_one_line_before_any_run(tmp_path, capsys, case, text, fragment):
    spec = _write(tmp_path / "spec.toml", text)
    assert main(["sweep", spec, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"protocolscope: error: {spec}: "), err
    assert fragment in err, err
    assert not (tmp_path / "out").exists()


def test_game_params_is_a_table_in_a_spec(tmp_path):
    spec = load_spec(_write(tmp_path / "lewis.toml", """
[base]
game = "lewis"
[grid]
game_params = [{n_objects = 2}, {n_objects = 8}]
"""))
    assert [r.name for r in spec.runs] == ["game_params=n_objects=2",
                                           "game_params=n_objects=8"]
    assert spec.runs[1].config.make_game().n_objects == 8
    with pytest.raises(ProtocolscopeError, match="game_params must be a table, got 2"):
        load_spec(_write(tmp_path / "bad.toml", "[base]\ngame = 'lewis'\ngame_params = 2\n"))


@pytest.mark.parametrize("name,count", sorted(SHIPPED.items()))
def test_shipped_specs_parse(name, count):
    spec = load_spec(ROOT / "analysis" / "sweeps" / name)
    assert len(spec.runs) == count
    assert len({run.name for run in spec.runs}) == count


def test_fig3b_at_50k_trains_two_populations_of_three_seeds():
    spec = load_spec(ROOT / "analysis" / "sweeps" / "fig3b_switch4_50k.toml")
    assert {(r.config.method, r.config.seed) for r in spec.runs} == {
        (m, s) for m in ("dial", "rial") for s in (0, 1, 2)}
    assert {(r.config.epochs, r.config.n_agents) for r in spec.runs} == {(50000, 4)}
    tasks = [{"name": r.name, "config": dataclasses.asdict(r.config)} for r in spec.runs]
    groups = group_populations(tasks, workers=2)
    assert sorted(len(g["members"]) for g in groups) == [3, 3]


def test_every_shipped_spec_is_tested():
    assert sorted(p.name for p in (ROOT / "analysis" / "sweeps").glob("*.toml")) == sorted(SHIPPED)


def test_shipped_switch_spec_has_the_paper_variants():
    spec = load_spec(ROOT / "analysis" / "sweeps" / "fig3a_switch3.toml")
    variants = {(r.config.method, r.config.share_parameters, r.config.ns_init)
                for r in spec.runs}
    ind = "independent"
    assert variants == {("dial", True, ind), ("dial", False, ind), ("rial", True, ind),
                        ("rial", False, ind), ("nocomm", True, ind), ("rial", False, "copy")}
    copies = [r for r in spec.runs if r.config.ns_init == "copy"]
    assert sorted(r.config.seed for r in copies) == [0, 1, 2]
    assert {r.config.n_agents for r in spec.runs} == {3}
    assert {r.config.epochs for r in spec.runs} == {5000}


def test_plot_writes_a_png_of_mean_and_std_over_seeds(local_sweep, tmp_path, capsys):
    _, out, _ = local_sweep
    fig = tmp_path / "curves.png"
    assert main(["plot", str(out), "--out", str(fig)]) == 0
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "2 groups: method=dial (2); method=rial (2)" in capsys.readouterr().out
    two = tmp_path / "two.png"
    assert main(["plot", str(out / NAMES[0]), str(out / NAMES[1]), "--out", str(two),
                 "--metric", "loss"]) == 0
    assert "1 groups: parity/dial (2)" in capsys.readouterr().out
    assert two.stat().st_size > 0


def test_plot_of_a_directory_without_runs_is_one_line(tmp_path, capsys):
    assert main(["plot", str(tmp_path), "--out", str(tmp_path / "f.png")]) == 2
    assert "no run directories in it" in capsys.readouterr().err


def test_tensorboard_writes_event_files(tmp_path, capsys):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    assert main(["train", "parity", "--hidden", "8", "--epochs", "20", "--eval-every", "10",
                 "--eval-episodes", "20", "--out", str(out), "--quiet", "--tensorboard"]) == 0
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    assert set(events.Tags()["scalars"]) == {"wall_s", "train_reward", "test_reward",
                                             "test_normalised", "loss", "valid_reward",
                                             "valid_normalised"}
    assert [e.step for e in events.Scalars("test_normalised")] == [10, 20]


def test_tensorboard_missing_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    out = tmp_path / "run"
    assert main(["train", "parity", "--epochs", "1", "--out", str(out), "--tensorboard"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ('protocolscope: error: tensorboard logging needs the tensorboard package: '
                   'pip install "protocolscope[tensorboard]"')
    assert not out.exists()


def test_a_worker_skips_a_finished_run_it_sees(local_sweep):
    """With Ray the driver may not see the run directories; the worker plans each run."""
    spec, out, _ = local_sweep
    run = load_spec(spec).runs[1]
    result = run_one(RunTask(name=run.name, config=run.config.to_dict(), out=str(out / run.name)))
    assert (result.status, result.summary["final_epoch"], result.error) == ("skipped", 20, "")


def test_the_spec_in_the_docs_parses(tmp_path):
    text = (ROOT / "docs" / "sweeps.md").read_text(encoding="utf-8")
    block = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    spec = load_spec(_write(tmp_path / "doc.toml", block))
    assert len(spec.runs) == 3 * 2 * 3 - 3 + 2
    assert spec.runs[-1].name == "dial_shareTrue_sigma1_s0"


def test_resumed_tensorboard_run_drops_events_after_its_checkpoint(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    cfg = TrainConfig(game="parity", hidden=8, epochs=20, eval_every=10, eval_episodes=20)
    train(cfg, tmp_path, quiet=True, tensorboard=True)
    stale = SummaryWriter(str(tmp_path / "tensorboard"))  # as if logged, then killed
    stale.add_scalar("test_normalised", 999.0, 30)
    stale.close()
    train(TrainConfig(**{**cfg.to_dict(), "epochs": 30}), tmp_path, resume=True, quiet=True,
          tensorboard=True)
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    scalars = events.Scalars("test_normalised")
    assert [e.step for e in scalars] == [10, 20, 30]
    assert scalars[-1].value != 999.0


def test_backend_choices_and_run_option_defaults_come_from_the_code(monkeypatch, capsys):
    from protocolscope.cli import build_parser
    from protocolscope.sweep.backends import BACKENDS, LocalBackend
    from protocolscope.training.runoptions import RunOptions

    args = build_parser().parse_args(["sweep", "s.toml", "--out", "o"])
    assert (args.backend, args.workers, args.address) == ("local", None, None)
    assert RunOptions.from_args(args) == RunOptions()  # the flags' defaults are the record's
    assert set(RunOptions().to_dict()) == {"checkpoint_every", "checkpoint_seconds",
                                           "snapshot_every", "tensorboard", "force",
                                           "track_metrics", "track_episodes"}
    train_args = build_parser().parse_args(["train", "parity", "--out", "o",
                                            "--checkpoint-seconds", "5", "--force"])
    assert RunOptions.from_args(train_args) == RunOptions(checkpoint_seconds=5.0, force=True)

    class Elsewhere(LocalBackend):
        name = "elsewhere"

    monkeypatch.setitem(BACKENDS, "elsewhere", Elsewhere)
    assert build_parser().parse_args(["sweep", "s.toml", "--out", "o", "--backend",
                                      "elsewhere"]).backend == "elsewhere"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["sweep", "s.toml", "--out", "o", "--backend", "nope"])
    assert capsys.readouterr().err.strip() == (
        "protocolscope: error: argument --backend: invalid choice: 'nope' (choose from "
        "'local', 'ray', 'slurm', 'elsewhere')")
