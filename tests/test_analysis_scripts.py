"""Every analysis/ script runs on the committed results and writes its figures."""

import subprocess
import sys
from pathlib import Path

import pytest

ANALYSIS = Path(__file__).resolve().parent.parent / "analysis"
SCRIPTS = ["fig3_switch.py", "fig4_mnist.py", "fig5_histograms.py", "appb_parity.py",
           "appc_channel.py", "appc_sigma_sweep.py", "bench_scaling.py",
           "summary.py"]


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_runs(script, tmp_path):
    args = [sys.executable, str(ANALYSIS / script)]
    if script != "summary.py":
        args += ["--out", str(tmp_path)]
    done = subprocess.run(args, cwd=ANALYSIS, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    if script in ("appc_channel.py", "appb_parity.py", "appc_sigma_sweep.py", "bench_scaling.py"):
        assert list(tmp_path.glob("*.png")), done.stdout
    if script == "summary.py":
        assert "| configuration |" in done.stdout


def test_bench_alternatives_runs_one_variant():
    done = subprocess.run([sys.executable, str(ANALYSIS / "bench_alternatives.py"),
                           "--variants", "eager", "fused_rz", "--epochs", "1"],
                          cwd=ANALYSIS, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "eager:" in done.stdout and "fused_rz:" in done.stdout
    assert "failed" not in done.stderr
