import pytest

from protocolscope.cli import main
from protocolscope.config import TrainConfig
from protocolscope.training.bench import epoch_flops, format_table, run_bench


def test_epoch_flops_switch_n3_is_about_one_gflop():
    flops = epoch_flops(TrainConfig(game="switch"))
    # ~0.68 GFLOP: GRU1's input projection is folded, step 1 skips the recurrent matmuls
    assert 0.6e9 < flops < 1.2e9
    # linear in agents (rows) at fixed T; affine in T at fixed agents (step 1 is cheaper)
    f3 = epoch_flops(TrainConfig(game="switch", n_agents=3, n_steps=6))
    f6 = epoch_flops(TrainConfig(game="switch", n_agents=6, n_steps=6))
    f3_12 = epoch_flops(TrainConfig(game="switch", n_agents=3, n_steps=12))
    f3_18 = epoch_flops(TrainConfig(game="switch", n_agents=3, n_steps=18))
    assert abs(f6 / f3 - 2) < 1e-9
    assert abs((f3_18 - f3_12) / (f3_12 - f3) - 1) < 1e-9 and f3_12 > 2 * f3


def test_quick_bench_runs(tmp_path, capsys):
    result = run_bench(quick=True, warmup=1, repeats=2)
    assert set(result["sections"]) == {"methods", "agents", "batch"}
    row = result["sections"]["methods"][0]
    assert row["ms_per_epoch"] > 0 and row["ratio_to_bound"] > 0
    assert "ms/ep" in format_table(result)
    out = tmp_path / "b.json"
    assert main(["bench", "--quick", "--warmup", "1", "--repeats", "2", "--json", str(out)]) == 0
    assert out.exists()


def test_population_section_measures_every_size_against_the_single_run():
    from protocolscope.training.bench import format_table, run_bench

    result = run_bench(quick=True, warmup=1, repeats=2, sections=("population",))
    assert set(result["sections"]) == set()
    rows = result["population"]
    assert [r["members"] for r in rows] == [1, 2]
    for r in rows:
        assert r["ms_per_epoch"] > 0 and r["speedup"] > 0 and r["peak_gflops"] > 0
        assert r["run_epochs_per_s"] == pytest.approx(r["members"] * 1000 / r["ms_per_epoch"])
    assert "== population" in format_table(result)


def test_the_compiled_columns(monkeypatch):
    """--compile times every row compiled too (aot_eager here: the capture without C++)."""
    from protocolscope.training import compiled

    monkeypatch.setattr(compiled, "BACKEND", "aot_eager")
    result = run_bench(quick=True, warmup=1, repeats=2, sections=("methods", "population"),
                       compile=True)
    row = result["sections"]["methods"][0]
    assert row["compiled_ms_per_epoch"] > 0 and row["compile_s"] is not None
    assert row["compiled_ratio_to_bound"] == pytest.approx(
        row["compiled_ms_per_epoch"] / row["flop_bound_ms"])
    assert all(r["compiled_speedup"] > 0 for r in result["population"])
    table = format_table(result)
    assert "cms/ep" in table and "cspeedup" in table
    plain = format_table(run_bench(quick=True, warmup=1, repeats=2, sections=("methods",)))
    assert plain.splitlines()[-1].split()[-3:] == ["-", "-", "-"]  # not compiled: dashes
