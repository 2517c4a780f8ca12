"""The Slurm backend: its options, spec table and state mapping (everywhere), and sweeps
through a real one-node Slurm cluster (``.ci/slurm_up.sh``; docs/sweeps.md, "A test
cluster"): a small sweep submitted with ``sbatch`` and collected, jobs preempted by
``scontrol requeue`` and by the time-limit signal that resume to the curves of
uninterrupted runs, and a job over its memory limit reported failed with Slurm's reason.
The cluster tests skip, saying why, where no cluster answers."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from protocolscope import TrainConfig, train, train_population
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.runs.rundir import read_metrics
from protocolscope.sweep import load_spec, parse_spec, run_sweep
from protocolscope.sweep.backends.slurm import JobInfo, _log_reason, task_state
from protocolscope.sweep.slurm_options import SlurmOptions, parse_time
from protocolscope.sweep.task import RunTask, Task
from protocolscope.training.memory import check_held_at_once, parse_mem, slurm_allocation

BASE = {"game": "parity", "hidden": 16, "eval_every": 50, "eval_episodes": 20}


def _without_wall(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def _summary(path):
    with open(path, encoding="utf-8") as fh:
        return {row["run"]: row for row in csv.DictReader(fh)}


# ------------------------------------------------------------- without a cluster


@pytest.mark.parametrize("text,minutes", [("90", 90), (45, 45), ("1:30:00", 90),
                                          ("0:00:30", 1), ("45:00", 45), ("2-00:00:00", 2880),
                                          ("1-12", 2160)])
def test_time_limits_read_as_slurm_writes_them(text, minutes):
    assert parse_time(text) == minutes


@pytest.mark.parametrize("text,nbytes", [("4G", 4 * 2**30), ("500M", 500 * 2**20),
                                         ("2048", 2048 * 2**20), ("1t", 2**40)])
def test_memory_sizes_read_as_slurm_writes_them(text, nbytes):
    assert parse_mem(text) == nbytes


def test_the_options_become_submitit_parameters():
    options = SlurmOptions(partition="gpu", time="1:00:00", mem="3G", array_parallelism=4,
                           sbatch_args=("--qos=high", "--exclusive"), signal_delay_s=120)
    task = Task(runs=(RunTask(name="a", config={"threads": 2}, out="/x/a"),))
    assert options.executor_parameters(task, None) == {
        "time": 60, "cpus_per_task": 2, "ntasks_per_node": 1, "nodes": 1,
        "job_name": "protocolscope", "signal_delay_s": 120, "partition": "gpu", "mem": "3G",
        "array_parallelism": 4,
        "additional_parameters": {"signal": "USR1@120", "qos": "high", "exclusive": True}}
    assert SlurmOptions().executor_parameters(task, 3)["array_parallelism"] == 3


def test_a_spec_slurm_table_is_checked_and_the_flags_win(tmp_path):
    data = {"base": {**BASE, "epochs": 100}, "grid": {"seed": [0, 1]},
            "slurm": {"partition": "short", "time": 30, "mem": "1G"}}
    spec = parse_spec(data, source="s.toml")
    assert spec.slurm == {"partition": "short", "time": 30, "mem": "1G"}
    base = SlurmOptions.from_table(spec.slurm)
    assert base == SlurmOptions(partition="short", time="30", mem="1G")
    assert base.merged({"time": "5", "mem": None}) == SlurmOptions(partition="short",
                                                                    time="5", mem="1G")
    for table, message in [({"partitio": "x"}, "s.toml: unknown key 'partitio' in [slurm]"),
                           ({"time": "soon"}, "s.toml: [slurm] time must be minutes"),
                           ({"mem": "lots"}, "s.toml: [slurm] memory must be a size"),
                           ({"sbatch_args": ["qos=high"]},
                            "s.toml: [slurm] an extra sbatch argument is --name=value")]:
        with pytest.raises(ProtocolscopeError, match=message.replace("[", r"\[")):
            parse_spec({**data, "slurm": table}, source="s.toml")


def test_slurm_flags_are_refused_for_another_backend(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text('[base]\ngame = "parity"\nepochs = 1\n[grid]\nseed = [0]\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o"), "--mem", "1G"]) == 2
    assert capsys.readouterr().err.startswith(
        "protocolscope: error: --partition, --time, --cpus-per-task, --mem")
    assert not (tmp_path / "o").exists()


def test_slurm_states_map_to_the_summary_states():
    assert task_state(JobInfo("PENDING"), False) == "pending"
    assert task_state(JobInfo("PENDING", "BeginTime", restarts=1), False) == "requeued"
    assert task_state(JobInfo("RUNNING"), False) == "running"
    assert task_state(JobInfo("REQUEUED"), False) == "requeued"
    assert task_state(JobInfo("COMPLETED"), True) == "done"
    assert task_state(JobInfo("OUT_OF_MEMORY"), False) == "failed"
    assert task_state(JobInfo("FAILED", "NonZeroExitCode"), False) == "failed"
    assert task_state(None, False) == "failed"


def test_the_log_line_with_slurms_reason_is_found(tmp_path):
    log = tmp_path / "1_0_0_log.err"
    log.write_text("submitit INFO starting\nslurmstepd-vm: error: StepId=2.0 exceeded memory "
                   "limit (433217536 > 104857600), being killed\nsrun: error: task 0: Killed\n")
    assert _log_reason(log) == ("slurmstepd-vm: error: StepId=2.0 exceeded memory limit "
                                "(433217536 > 104857600), being killed")
    assert _log_reason(tmp_path / "missing") == ""


def test_the_memory_of_a_slurm_job_bounds_what_a_run_may_use(monkeypatch):
    monkeypatch.setattr("protocolscope.training.memory._own_rss", lambda: 100 * 2**20)
    assert slurm_allocation({"SLURM_MEM_PER_NODE": "1024"}) == 924 * 2**20
    assert slurm_allocation({"SLURM_MEM_PER_CPU": "512", "SLURM_CPUS_ON_NODE": "2"}) == \
        924 * 2**20
    assert slurm_allocation({}) is None


def test_tasks_held_at_once_are_refused_with_the_numbers():
    needs = [("a", 3 * 2**30), ("b", 2**30)]
    assert check_held_at_once(needs, 4 * 2**30, "here") == 4 * 2**30
    with pytest.raises(ProtocolscopeError) as err:
        check_held_at_once(needs, 3 * 2**30, "on 2 local workers")
    assert str(err.value) == (
        "the 2 tasks held at once on 2 local workers need about 4.0 GiB of memory (a 3.0 GiB, "
        "b 1.0 GiB) but 3.0 GiB is available; run fewer at a time (--workers) or smaller ones, "
        "or --force to try anyway")
    assert check_held_at_once(needs, 2**30, "here", force=True) == 4 * 2**30


def test_a_slurm_task_too_big_for_its_mem_is_refused_before_submitting(tmp_path):
    pytest.importorskip("submitit")
    spec = parse_spec({"base": {**BASE, "epochs": 10, "batch_size": 100000, "hidden": 128},
                       "grid": {"seed": [0, 1]}})
    with pytest.raises(ProtocolscopeError, match=r"the 1 task held at once in a Slurm task "
                       r"of --mem 1G needs about .* GiB of memory \(seed=0\+seed=1 "):
        run_sweep(spec, tmp_path / "o", backend="slurm", slurm={"mem": "1G"}, quiet=True)
    assert not (tmp_path / "o").exists()


def test_the_local_pool_refuses_runs_that_do_not_fit_together(tmp_path, monkeypatch):
    import protocolscope.training.memory as memory

    spec = parse_spec({"base": {**BASE, "epochs": 10}, "grid": {"hidden": [16, 32]}})
    one = memory.estimate_memory(spec.runs[1].config).total
    monkeypatch.setattr(memory, "available_memory", lambda: one + 2**20)  # room for one
    with pytest.raises(ProtocolscopeError, match="the 2 tasks held at once on 2 local workers"):
        run_sweep(spec, tmp_path / "o", workers=2, quiet=True)
    assert not (tmp_path / "o").exists()
    assert run_sweep(spec, tmp_path / "o", workers=1, quiet=True).count("done") == 2


# ------------------------------------------------------------- a real cluster


def _cluster_reason() -> str | None:
    """Why the cluster tests cannot run here, or None."""
    try:
        import submitit  # noqa: F401
    except ImportError:
        return "submitit is not installed"
    if shutil.which("sbatch") is None or shutil.which("sinfo") is None:
        return "no Slurm commands (start one: bash .ci/slurm_up.sh)"
    try:
        out = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True,
                             timeout=15)
    except (OSError, subprocess.SubprocessError) as err:
        return f"sinfo did not answer: {err}"
    if out.returncode != 0 or not any(s in out.stdout for s in ("idle", "mix", "alloc")):
        return f"no Slurm node is up: {(out.stderr or out.stdout).strip()[:200]}"
    return None


_REASON = _cluster_reason()
cluster = pytest.mark.skipif(_REASON is not None, reason=f"no Slurm cluster: {_REASON}")


def _spec(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _jobs(out: Path) -> list[dict]:
    return json.loads((out / "slurm" / "jobs.json").read_text())["jobs"]


@cluster
def test_a_small_sweep_goes_through_sbatch_and_comes_back(tmp_path, capsys):
    spec = _spec(tmp_path, """
name = "{method}_s{seed}"
[base]
game = "parity"
hidden = 16
epochs = 200
eval_every = 50
eval_episodes = 20
[grid]
method = ["dial"]
seed = [0, 1]
[slurm]
time = "10"
mem = "2G"
""")
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--backend", "slurm"]) == 0
    captured = capsys.readouterr()
    assert "wrote" in captured.out and "2 done, 0 skipped, 0 failed" in captured.out
    rows = _summary(out / "summary.csv")
    assert {n: (r["status"], r["final_epoch"]) for n, r in rows.items()} == {
        "dial_s0": ("done", "200"), "dial_s1": ("done", "200")}
    jobs = _jobs(out)  # one array task for the population of two seeds
    assert [(j["task"], j["state"]) for j in jobs] == [("dial_s0+dial_s1", "done")]
    script = next((out / "slurm").glob("*_submission.sh")).read_text()
    assert "#SBATCH --mem=2G" in script and "#SBATCH --signal=USR1@90" in script
    assert "#SBATCH --time=10" in script
    job = jobs[0]["job_id"]
    assert (out / "slurm" / f"{job}_0_log.out").exists()  # logs under the sweep directory
    ref = tmp_path / "ref"  # the same population, trained here
    train_population(TrainConfig(**BASE, epochs=200), [0, 1], ref, quiet=True)
    for seed in (0, 1):
        assert _without_wall(read_metrics(out / f"dial_s{seed}" / "metrics.csv")) == \
            _without_wall(read_metrics(ref / f"seed-{seed}" / "metrics.csv"))
    # run again: everything finished is skipped, nothing is submitted
    assert main(["sweep", str(spec), "--out", str(out), "--backend", "slurm"]) == 0
    assert "2 finished (skipped), 0 to resume, 0 to start" in capsys.readouterr().err
    assert [j["job_id"] for j in _jobs(out)] == [job]


def _wait_for_rows(path: Path, epoch: int, deadline: float) -> None:
    while time.monotonic() < deadline:
        if path.exists() and (rows := read_metrics(path)) and rows[-1]["epoch"] >= epoch:
            return
        time.sleep(0.1)
    raise AssertionError(f"{path} did not reach epoch {epoch} in time")


def _slurm(*args: str) -> str:
    done = subprocess.run(list(args), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, (args, done.stderr)
    return done.stdout


@cluster
def test_preempted_and_timed_out_jobs_requeue_and_finish_with_the_same_curves(tmp_path):
    """Two jobs, mid-run: one requeued by Slurm (``scontrol requeue``: SIGTERM, then back
    to the queue), one sent the time-limit signal the tasks ask for (``scancel
    --signal=USR1``: it checkpoints and requeues itself).  Both resume from their
    checkpoint and end with metrics.csv equal to an uninterrupted run's."""
    epochs = 1000  # about 20 s a run on this shared 2-core machine
    spec = _spec(tmp_path, f"""
[base]
game = "parity"
epochs = {epochs}
eval_every = 50
eval_episodes = 20
[grid]
hidden = [16, 24]
[slurm]
time = "10"
mem = "2G"
""")
    out = tmp_path / "out"
    outcome: dict = {}

    def drive():
        try:  # a checkpoint only when asked: a signal is the only way to one mid-run
            outcome["result"] = run_sweep(spec, out, backend="slurm", quiet=True,
                                          checkpoint_every=100000, checkpoint_seconds=1000)
        except BaseException as err:  # noqa: BLE001 - re-raised in the test's thread
            outcome["error"] = err

    driver = threading.Thread(target=drive, daemon=True)
    driver.start()
    deadline = time.monotonic() + 240
    while not (out / "slurm" / "jobs.json").exists():
        assert time.monotonic() < deadline and driver.is_alive(), outcome
        time.sleep(0.2)
    jobs = {j["task"]: j["job_id"] for j in _jobs(out)}
    assert sorted(jobs) == ["hidden=16", "hidden=24"]
    for name in jobs:
        _wait_for_rows(out / name / "metrics.csv", 150, deadline)
    _slurm("scontrol", "requeue", jobs["hidden=16"])
    _slurm("scancel", "--signal=USR1", jobs["hidden=24"])
    stopped = {}
    for name in jobs:  # each checkpoints where it was, mid-run, then goes back to the queue
        while name not in stopped:
            assert time.monotonic() < deadline, f"{name} wrote no checkpoint"
            try:
                from protocolscope import load_checkpoint

                stopped[name] = load_checkpoint(out / name / "checkpoint.pt").epoch
            except ProtocolscopeError:
                time.sleep(0.2)
        assert 150 <= stopped[name] < epochs, (name, stopped)
    # A requeued job waits out Slurm's requeue delay (pending, reason BeginTime); let it
    # start now, a few seconds after its first sitting has stopped (released sooner, Slurm
    # may allocate it while the node still ends the old one: "Job credential revoked").
    pending_since: dict[str, float] = {}
    while driver.is_alive() and time.monotonic() < deadline:
        for job in jobs.values():
            info = _slurm("scontrol", "show", "job", "-o", job.split("_")[0])
            record = next((line for line in info.splitlines()
                           if f"ArrayTaskId={job.split('_')[1]} " in line), "")
            if "JobState=PENDING" in record and "Reason=BeginTime" in record:
                pending_since.setdefault(job, time.monotonic())
                if time.monotonic() - pending_since[job] > 5:
                    subprocess.run(["scontrol", "update", f"jobid={job}", "StartTime=now"],
                                   capture_output=True, timeout=60)
        time.sleep(1.0)
    driver.join(timeout=1.0)
    assert not driver.is_alive(), "the sweep did not finish in time"
    assert "error" not in outcome, outcome.get("error")
    result = outcome["result"]
    assert [(r["run"], r["status"]) for r in result.rows] == [("hidden=16", "done"),
                                                             ("hidden=24", "done")]
    recorded = {j["task"]: j for j in _jobs(out)}
    assert all(j["state"] == "done" and j["restarts"] >= 1 for j in recorded.values())
    for name, hidden in (("hidden=16", 16), ("hidden=24", 24)):
        segments = json.loads((out / name / "run.json").read_text())["segments"]
        assert [s["resumed_from_epoch"] for s in segments] == [None, stopped[name]]
        train(TrainConfig(**{**BASE, "hidden": hidden}, epochs=epochs), tmp_path / "ref" / name,
              quiet=True)
        got = read_metrics(out / name / "metrics.csv")
        assert [r["epoch"] for r in got] == list(range(50, epochs + 1, 50))
        assert _without_wall(got) == _without_wall(
            read_metrics(tmp_path / "ref" / name / "metrics.csv")), name


@cluster
def test_a_job_over_its_memory_limit_fails_with_slurms_reason_and_the_others_finish(
        tmp_path, capsys):
    spec = _spec(tmp_path, """
name = "b{batch_size}_s{seed}"
[base]
game = "parity"
hidden = 128
epochs = 100
eval_every = 50
eval_episodes = 20
[grid]
batch_size = [32]
seed = [0, 1]
[[include]]
batch_size = 65536
seed = 0
[slurm]
time = "10"
mem = "1500M"
""")
    out = tmp_path / "out"
    # --force: past the check that would refuse the big run before submitting it
    code = main(["sweep", str(spec), "--out", str(out), "--backend", "slurm", "--force",
                 "--workers", "3", "--no-population"])
    assert code == 1
    rows = _summary(out / "summary.csv")
    assert {n: r["status"] for n, r in rows.items()} == {
        "b32_s0": "done", "b32_s1": "done", "b65536_s0": "failed"}
    error = rows["b65536_s0"]["error"]
    assert "exceeded memory limit" in error or "OUT_OF_MEMORY" in error, error
    assert error.startswith("slurm job ") and "log " in error
    assert f"FAILED b65536_s0: {error}" in capsys.readouterr().err
    assert load_spec(out / "spec.toml").slurm == {"time": "10", "mem": "1500M"}


@cluster
def test_no_wait_leaves_the_jobs_queued_and_a_rerun_collects_them(tmp_path, capsys):
    """``--no-wait`` submits and writes a summary of pending or running runs; the sweep run
    again submits nothing new: it collects the job still queued or running."""
    spec = _spec(tmp_path, """
[base]
game = "parity"
hidden = 16
epochs = 1000
eval_every = 50
eval_episodes = 20
[grid]
seed = [0, 1]
[slurm]
time = "10"
""")
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--backend", "slurm",
                 "--no-wait"]) == 0
    assert "2 still queued or running on Slurm" in capsys.readouterr().out
    rows = _summary(out / "summary.csv")
    assert {r["status"] for r in rows.values()} <= {"pending", "running"}, rows
    job = [j["job_id"] for j in _jobs(out)]
    assert len(job) == 1  # one task: the population of both seeds
    assert main(["sweep", str(spec), "--out", str(out), "--backend", "slurm"]) == 0
    captured = capsys.readouterr()
    assert f"slurm job {job[0]} of an earlier sitting is" in captured.err
    assert "2 done, 0 skipped, 0 failed" in captured.out
    assert [j["job_id"] for j in _jobs(out)] == job
    assert {r["final_epoch"] for r in _summary(out / "summary.csv").values()} == {"1000"}


if __name__ == "__main__":  # pragma: no cover - why the cluster tests would skip
    print(_REASON or "a Slurm cluster answers")
    sys.exit(0)
