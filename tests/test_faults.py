"""Faults at sweep scale: a full disk, bad paths, a second process on a run directory,
a killed sweep driver, a configuration too big for the machine, a crash before the
first checkpoint.  Each test is a row of the fault table in docs/reliability.md."""

from __future__ import annotations

import errno
import importlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import protocolscope.runs.storage as storage
import protocolscope.training.memory as memory
from protocolscope import TrainConfig, load_checkpoint, train
from protocolscope.cli import main
from protocolscope.errors import ProtocolscopeError
from protocolscope.runs import rundir
from protocolscope.runs.rundir import LOCK_FILE, RunDirHeld, read_metrics
from protocolscope.training.learner import Learner
from protocolscope.training.loop import TrainingStopped, request_stop

TINY = TrainConfig(game="parity", hidden=8, epochs=30, eval_every=10, eval_episodes=20)
TINY_ARGS = ["parity", "--hidden", "8", "--epochs", "30", "--eval-every", "10",
             "--eval-episodes", "20", "--quiet"]
# the module, not the function that protocolscope/__init__.py exports under the same name
train_module = importlib.import_module("protocolscope.training.loop")
posix_only = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals and flock")
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "protocolscope.cli", *args]


def _without_wall(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith("protocolscope: error: "), err
    return err


def _leftovers(directory: Path) -> list[str]:
    """Temporary files of atomic writes left in ``directory`` (there must be none)."""
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(".tmp"))


# ------------------------------------------------------------------ OS errors on output


def _disk_full_after(half_of: str, monkeypatch):
    """Make storage's writes of files whose temporary name contains ``half_of`` write half
    their bytes, then fail with ENOSPC, as a full disk does."""
    real = storage._write_fd

    def full(fd: int, data: bytes) -> None:
        if half_of in os.readlink(f"/proc/self/fd/{fd}"):
            os.write(fd, data[: len(data) // 2])
            os.close(fd)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(fd, data)

    monkeypatch.setattr(storage, "_write_fd", full)


@linux_only
def test_disk_full_at_a_checkpoint_is_one_line_and_leaves_nothing_half_written(
        tmp_path, monkeypatch, capsys):
    _disk_full_after(".checkpoint.pt.", monkeypatch)
    out = tmp_path / "run"
    assert main(["train", *TINY_ARGS, "--checkpoint-every", "10", "--out", str(out)]) == 2
    err = _one_error_line(capsys)
    assert err == f"protocolscope: error: cannot write {out}/checkpoint.pt: No space left on device"
    assert not (out / "checkpoint.pt").exists() and _leftovers(out) == []
    lines = (out / "metrics.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in lines] == ["epoch", "10"]  # whole lines only


@linux_only
def test_disk_full_when_sampling_leaves_no_file(tmp_path, monkeypatch, capsys):
    train(TINY, tmp_path / "run", quiet=True)
    _disk_full_after(".e.npz.", monkeypatch)
    out = tmp_path / "e.npz"
    assert main(["sample", str(tmp_path / "run" / "checkpoint.pt"), "--episodes", "10",
                 "--out", str(out)]) == 2
    assert _one_error_line(capsys).endswith(f"cannot write {out}: No space left on device")
    assert not out.exists() and _leftovers(tmp_path) == []


def test_disk_full_while_appending_a_metrics_row_keeps_the_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "metrics.csv"
    path.write_text("epoch,loss\n10,0.5\n")

    def full(fd: int, data: bytes) -> None:
        os.write(fd, data[:3])
        os.close(fd)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(storage, "_write_fd", full)
    with pytest.raises(ProtocolscopeError, match="metrics.csv: No space left on device"):
        storage.append_line(path, "20,0.25\n")
    assert path.read_text() == "epoch,loss\n10,0.5\n"


def test_permission_denied_is_one_line_naming_the_path(tmp_path, monkeypatch, capsys):
    def denied(fd: int, data: bytes) -> None:
        os.close(fd)
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(storage, "_write_fd", denied)
    out = tmp_path / "channel.png"
    assert main(["capacity", "--sigma", "2", "--plot", str(out)]) == 2
    assert _one_error_line(capsys).endswith(f"cannot write {out}: Permission denied")
    assert not out.exists() and _leftovers(tmp_path) == []


def test_name_too_long_is_one_line(tmp_path, capsys):
    long = "x" * 300
    assert main(["train", *TINY_ARGS, "--out", str(tmp_path / long)]) == 2
    assert _one_error_line(capsys).endswith("File name too long")
    assert main(["plot", str(tmp_path), "--out", str(tmp_path / f"{long}.png")]) == 2
    assert _one_error_line(capsys).endswith(f"{long}.png: File name too long")
    # a long but legal name is written: the temporary file's name is kept short
    storage.atomic_write_text(tmp_path / ("y" * 250), "ok")
    assert (tmp_path / ("y" * 250)).read_text() == "ok"


def test_a_path_under_a_regular_file_is_one_line(tmp_path, capsys):
    # as root, chmod does not stop writes; a path under a file fails for everyone (ENOTDIR)
    (tmp_path / "afile").write_text("x")
    assert main(["capacity", "--sigma", "2", "--plot", str(tmp_path / "afile" / "c.png")]) == 2
    assert "cannot write" in _one_error_line(capsys)


def test_an_os_error_that_escapes_a_command_is_still_one_line(monkeypatch, capsys):
    import protocolscope.cli as cli

    def broken(args):
        raise OSError(errno.EIO, os.strerror(errno.EIO), "/some/file")

    monkeypatch.setattr(cli, "cmd_games", broken)
    assert main(["games"]) == 2
    assert _one_error_line(capsys) == "protocolscope: error: /some/file: Input/output error"


# -------------------------------------------------------------------- the run-dir lock

HOLDER = textwrap.dedent("""
    import sys, time
    from protocolscope.runs.rundir import lock_run_dir
    lock = lock_run_dir(sys.argv[1])
    print("locked", flush=True)
    time.sleep(120)
""")


def _hold(directory: Path) -> subprocess.Popen:
    directory.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(directory)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


@posix_only
def test_a_live_holder_refuses_train_resume_and_overwrite_then_its_stale_lock_is_taken(
        tmp_path, capsys):
    out = tmp_path / "run"
    train(TINY, out, quiet=True)
    holder = _hold(out)
    try:
        for extra in ([], ["--resume"], ["--overwrite"]):
            assert main(["train", *TINY_ARGS, "--epochs", "40", "--out", str(out), *extra]) == 2
            err = _one_error_line(capsys)
            assert f"{out} is in use by pid {holder.pid} on " in err, err
        assert load_checkpoint(out / "checkpoint.pt").epoch == 30  # untouched
    finally:
        holder.kill()  # SIGKILL: the kernel drops its flock; the file stays behind
        holder.wait()
    assert json.loads((out / LOCK_FILE).read_text())["pid"] == holder.pid
    assert main(["train", *TINY_ARGS, "--epochs", "40", "--out", str(out), "--resume"]) == 0
    assert load_checkpoint(out / "checkpoint.pt").epoch == 40


@posix_only
def test_a_lock_file_of_a_dead_process_is_taken_over(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / LOCK_FILE).write_text('{"pid": 999999999, "host": "gone", "since": "then"}\n')
    train(TINY, out, quiet=True)
    assert json.loads((out / LOCK_FILE).read_text())["pid"] == os.getpid()
    with pytest.raises(RunDirHeld):  # while held, even this process cannot take it twice
        with rundir.lock_run_dir(out):
            rundir.lock_run_dir(out)


@posix_only
def test_a_sweep_reports_a_held_run_and_trains_the_others(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    # a grid over hidden, not seed: runs that differ only in their seed may be trained as
    # one population, which one held member holds entirely
    spec.write_text('[base]\ngame = "parity"\nepochs = 20\neval_every = 10\n'
                    'eval_episodes = 20\n[grid]\nhidden = [8, 12]\n')
    holder = _hold(tmp_path / "out" / "hidden=12")
    try:
        assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "1",
                     "--quiet"]) == 1
    finally:
        holder.kill()
        holder.wait()
    captured = capsys.readouterr()
    assert "1 done, 0 skipped, 0 failed, 1 held by another process" in captured.out
    assert f"held hidden=12: {tmp_path / 'out' / 'hidden=12'} is in use by pid {holder.pid}" \
        in captured.err
    summary = (tmp_path / "out" / "summary.csv").read_text().splitlines()
    assert [line.split(",")[2] for line in summary[1:]] == ["done", "held"]


# -------------------------------------------------------- workers die with their driver

# 1,000 epochs: long enough that one worker cannot finish before the other, started late
# on a loaded machine, has written its first checkpoint (300 was, once: [252, 300])
KILL_BASE = {"game": "parity", "epochs": 1000, "eval_every": 10, "eval_episodes": 20}
KILL_SPEC = "[base]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in KILL_BASE.items()) + \
    "[grid]\nhidden = [8, 12]\n"  # not seeds: those may train as one population
RUNS = ("hidden=8", "hidden=12")


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def _running(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] not in "ZX"  # a zombie has stopped


@linux_only
def test_sigkilled_sweep_driver_takes_its_workers_along_and_the_rerun_matches(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(KILL_SPEC)
    sweep = ["sweep", str(spec), "--workers", "2", "--checkpoint-every", "50", "--quiet",
             "--out", str(tmp_path / "crashed")]
    crashed = tmp_path / "crashed"
    driver = subprocess.Popen(_cli(*sweep))
    deadline = time.time() + 90
    while not all((crashed / r / "checkpoint.pt").exists() for r in RUNS):
        assert time.time() < deadline and driver.poll() is None
        time.sleep(0.05)
    family = _descendants(driver.pid)  # the forkserver, the workers, the resource tracker
    assert len(family) >= 3, family
    driver.kill()
    driver.wait()
    deadline = time.time() + 15
    while any(_running(pid) for pid in family) and time.time() < deadline:
        time.sleep(0.1)
    assert [pid for pid in family if _running(pid)] == []
    epochs = [load_checkpoint(crashed / r / "checkpoint.pt").epoch for r in RUNS]
    assert all(e < KILL_BASE["epochs"] for e in epochs), epochs  # killed mid-run
    rerun = subprocess.Popen(_cli(*sweep))
    for hidden, run in zip((8, 12), RUNS, strict=True):  # meanwhile, the uninterrupted runs
        train(TrainConfig(**KILL_BASE, hidden=hidden), tmp_path / run, quiet=True)
    assert rerun.wait() == 0
    for run in RUNS:
        rows = read_metrics(crashed / run / "metrics.csv")
        got = [r["epoch"] for r in rows]
        assert got == sorted(set(got)) and got[-1] == KILL_BASE["epochs"]  # strictly increasing
        assert _without_wall(rows) == _without_wall(read_metrics(tmp_path / run / "metrics.csv"))


# ------------------------------------------------------------------ memory estimate


def test_a_configuration_too_big_for_the_machine_is_refused_instantly(tmp_path, capsys):
    start = time.perf_counter()
    assert main(["train", "switch", "--batch-size", "10000000", "--out",
                 str(tmp_path / "big")]) == 2
    assert time.perf_counter() - start < 10
    err = _one_error_line(capsys)
    assert "needs about" in err and "GiB is available" in err and "--force" in err
    assert not (tmp_path / "big").exists()


def test_force_skips_the_memory_refusal(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(memory, "available_memory", lambda: 2**20)  # a 1 MiB machine
    with pytest.raises(ProtocolscopeError, match="MiB is available"):
        train(TINY, tmp_path / "a", quiet=True)
    assert not (tmp_path / "a").exists()
    assert train(TINY, tmp_path / "a", quiet=True, force=True).final["epoch"] == 30
    assert main(["train", *TINY_ARGS, "--out", str(tmp_path / "b"), "--force"]) == 0


def test_the_estimate_grows_with_the_batch_and_fits_a_default_run():
    small = memory.estimate_memory(TrainConfig(game="switch"))
    big = memory.estimate_memory(TrainConfig(game="switch", batch_size=3200))
    assert 10 * 2**20 < small.total < 200 * 2**20
    assert big.train_bytes == 100 * small.train_bytes
    assert memory.available_memory() > 0


# ------------------------------------------------- resume without checkpoint, cadence


def test_resume_of_a_run_killed_before_its_first_checkpoint_starts_over(tmp_path, capsys):
    out = tmp_path / "run"
    train(TINY, out, quiet=True)
    (out / "checkpoint.pt").unlink()  # as if killed before the first checkpoint
    assert main(["train", *TINY_ARGS, "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err.strip()
    assert err == (f"protocolscope: notice: {out} has no checkpoint yet (stopped before its "
                   "first one); starting it over")
    train(TINY, tmp_path / "ref", quiet=True)
    assert _without_wall(read_metrics(out / "metrics.csv")) == _without_wall(
        read_metrics(tmp_path / "ref" / "metrics.csv"))
    (out / "checkpoint.pt").unlink()
    with pytest.raises(ProtocolscopeError, match="different config"):
        train(TrainConfig(**{**TINY.to_dict(), "lr": 1e-3}), out, resume=True, quiet=True)


class _FakeClock:
    """50 s of training per epoch, on the checkpoint clock."""

    def __init__(self, monkeypatch, crash_at: int | None = None) -> None:
        self.now, self.epochs, self.crash_at = 0.0, 0, crash_at
        real = Learner.train_epoch

        def epoch(learner, generator, number=None):
            self.epochs += 1
            if self.epochs == self.crash_at:
                raise RuntimeError("power cut")
            self.now += 50.0
            return real(learner, generator, number)

        monkeypatch.setattr(Learner, "train_epoch", epoch)
        monkeypatch.setattr(train_module, "_clock", lambda: self.now)


def test_checkpoints_are_at_most_checkpoint_seconds_apart(tmp_path, monkeypatch):
    _FakeClock(monkeypatch)
    saved = []
    real_save = train_module.save_checkpoint

    def save(path, config, net, epoch, **kwargs):
        if Path(path).name == "checkpoint.pt":  # not best.pt
            saved.append(epoch)
        real_save(path, config, net, epoch, **kwargs)

    monkeypatch.setattr(train_module, "save_checkpoint", save)
    train(TINY, tmp_path / "run", quiet=True, checkpoint_every=1000, checkpoint_seconds=120)
    assert saved == [3, 6, 9, 12, 15, 18, 21, 24, 27, 30]  # 150 s apart, never more


def test_a_crash_after_a_checkpoint_between_evaluations_resumes_exactly(tmp_path, monkeypatch):
    train(TINY, tmp_path / "ref", quiet=True)
    reference = read_metrics(tmp_path / "ref" / "metrics.csv")
    clock = _FakeClock(monkeypatch, crash_at=17)
    with pytest.raises(RuntimeError, match="power cut"):
        train(TINY, tmp_path / "run", quiet=True, checkpoint_seconds=120)
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt").epoch == 15  # mid-interval
    clock.crash_at = None
    train(TINY, tmp_path / "run", resume=True, quiet=True, checkpoint_seconds=120)
    assert _without_wall(read_metrics(tmp_path / "run" / "metrics.csv")) == _without_wall(
        reference)


def test_request_stop_checkpoints_and_the_resume_is_exact(tmp_path, monkeypatch):
    train(TINY, tmp_path / "ref", quiet=True)
    reference = read_metrics(tmp_path / "ref" / "metrics.csv")
    real = Learner.train_epoch
    calls = []

    def epoch(learner, generator, number=None):
        calls.append(1)
        if len(calls) == 13:
            request_stop()  # as the SIGTERM handler of a sweep worker does
        return real(learner, generator, number)

    monkeypatch.setattr(Learner, "train_epoch", epoch)
    with pytest.raises(TrainingStopped, match="stopped on request at epoch 13"):
        train(TINY, tmp_path / "run", quiet=True)
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt").epoch == 13
    train(TINY, tmp_path / "run", resume=True, quiet=True)
    assert _without_wall(read_metrics(tmp_path / "run" / "metrics.csv")) == _without_wall(
        reference)


@posix_only
def test_a_sweep_worker_exits_at_once_on_sigterm_when_idle(tmp_path):
    code = ("import os, signal, time\nfrom protocolscope.sweep import _worker_init\n"
            "_worker_init(os.getppid())\nos.kill(os.getpid(), signal.SIGTERM)\ntime.sleep(30)")
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM
    assert time.perf_counter() - start < 20


# ------------------------------------------------------ stop signals: preemption loses nothing


@posix_only
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGUSR1],
                         ids=["TERM", "INT", "USR1"])
def test_a_stop_signal_checkpoints_the_current_epoch_and_the_resume_is_exact(
        tmp_path, monkeypatch, capsys, signum):
    """The signal arrives during epoch 13: epoch 13 is finished and checkpointed (nothing
    lost), the lock released, one line, exit 128 + signum; the resume matches."""
    train(TINY, tmp_path / "ref", quiet=True)
    real = Learner.train_epoch
    calls = []

    def epoch(learner, generator, number=None):
        calls.append(1)
        if len(calls) == 13:
            os.kill(os.getpid(), signum)  # delivered to the main thread, mid-epoch
        return real(learner, generator, number)

    monkeypatch.setattr(Learner, "train_epoch", epoch)
    out = tmp_path / "run"
    before = signal.getsignal(signum)
    assert main(["train", *TINY_ARGS, "--out", str(out)]) == 128 + signum
    err = capsys.readouterr().err.strip()
    name = signal.Signals(signum).name
    assert err == (f"protocolscope: stopped by {name}: training stopped on request at epoch 13; "
                   f"{out} holds epoch 13, continue with --resume")
    assert load_checkpoint(out / "checkpoint.pt").epoch == 13
    assert [r["epoch"] for r in read_metrics(out / "metrics.csv")] == [10]
    assert len(calls) == 13  # no epoch after it
    assert signal.getsignal(signum) is before  # the handler is put back
    with rundir.lock_run_dir(out):  # the lock was given back
        pass
    monkeypatch.setattr(Learner, "train_epoch", real)
    assert main(["train", *TINY_ARGS, "--out", str(out), "--resume"]) == 0
    assert _without_wall(read_metrics(out / "metrics.csv")) == _without_wall(
        read_metrics(tmp_path / "ref" / "metrics.csv"))


@posix_only
def test_a_stop_signal_before_training_exits_at_once_with_one_line(tmp_path, monkeypatch,
                                                                    capsys):
    def memory_check(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(train_module, "check_memory", memory_check)
    assert main(["train", *TINY_ARGS, "--out", str(tmp_path / "run")]) == 143
    assert capsys.readouterr().err.strip() == (
        "protocolscope: stopped by SIGTERM: nothing to checkpoint")
    assert not (tmp_path / "run").exists()


@posix_only
def test_sigterm_to_a_training_process_loses_nothing_and_the_resume_matches(tmp_path):
    """A real ``protocolscope train`` process, SIGTERMed mid-run before any periodic
    checkpoint (every 5,000 epochs or 1,000 s): it checkpoints the epoch it was in, exits
    with 143 and one line; every epoch it trained is in the checkpoint, and the resumed
    run's metrics.csv equals an uninterrupted run's, wall time aside."""
    args = ["parity", "--hidden", "16", "--epochs", "600", "--eval-every", "10",
            "--eval-episodes", "20", "--checkpoint-every", "5000", "--checkpoint-seconds",
            "1000", "--quiet"]
    out = tmp_path / "live"
    proc = subprocess.Popen(_cli("train", *args, "--out", str(out)), stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 120
    seen = []
    while len(seen) < 5:  # 50 epochs trained, no checkpoint yet
        assert time.time() < deadline and proc.poll() is None, proc.poll()
        seen = read_metrics(out / "metrics.csv") if (out / "metrics.csv").exists() else []
        time.sleep(0.02)
    assert not (out / "checkpoint.pt").exists()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143
    stopped = load_checkpoint(out / "checkpoint.pt").epoch
    assert err.strip() == (f"protocolscope: stopped by SIGTERM: training stopped on request "
                           f"at epoch {stopped}; {out} holds epoch {stopped}, continue with "
                           "--resume")
    rows = read_metrics(out / "metrics.csv")
    # every evaluation written before the signal is covered, and no epoch was trained past
    # the checkpoint (the process stopped right after it): nothing is trained twice
    assert seen[-1]["epoch"] <= stopped < 600 and rows[-1]["epoch"] <= stopped
    assert subprocess.run(_cli("train", *args, "--out", str(out), "--resume")).returncode == 0
    ref = tmp_path / "ref"
    assert subprocess.run(_cli("train", *args, "--out", str(ref))).returncode == 0
    assert _without_wall(read_metrics(out / "metrics.csv")) == _without_wall(
        read_metrics(ref / "metrics.csv"))
    segments = json.loads((out / "run.json").read_text())["segments"]
    assert [s["resumed_from_epoch"] for s in segments] == [None, stopped]


@linux_only
def test_a_sigtermed_sweep_driver_stops_its_workers_after_a_checkpoint_and_the_rerun_matches(
        tmp_path):
    """SIGTERM to the driver of a local sweep (no periodic checkpoint before it): the
    driver cancels its workers, each checkpoints the epoch it was in and exits; the driver
    exits with 143 and one line; the rerun resumes both runs to an uninterrupted run's
    metrics.csv."""
    spec = tmp_path / "spec.toml"
    spec.write_text(KILL_SPEC)
    crashed = tmp_path / "stopped"
    sweep = ["sweep", str(spec), "--workers", "2", "--checkpoint-every", "100000",
             "--checkpoint-seconds", "1000", "--quiet", "--out", str(crashed)]
    driver = subprocess.Popen(_cli(*sweep), stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 90
    seen = {}
    while len(seen) < len(RUNS):
        assert time.time() < deadline and driver.poll() is None
        for run in RUNS:
            path = crashed / run / "metrics.csv"
            if path.exists() and read_metrics(path):
                seen[run] = read_metrics(path)[-1]["epoch"]
        time.sleep(0.05)
    assert not any((crashed / r / "checkpoint.pt").exists() for r in RUNS)
    family = _descendants(driver.pid)
    driver.send_signal(signal.SIGTERM)
    _, err = driver.communicate(timeout=60)
    assert driver.returncode == 143
    lines = err.strip().splitlines()
    assert "Traceback" not in err and (
        "protocolscope: stopped by SIGTERM: the runs in flight checkpoint their epoch and "
        "stop; run the sweep again to resume them") in lines
    stops = sorted(line for line in lines if "training stopped on request" in line)
    assert [line.split(":")[1].strip() for line in stops] == sorted(RUNS)  # one per worker
    deadline = time.time() + 15
    while any(_running(pid) for pid in family) and time.time() < deadline:
        time.sleep(0.1)
    assert [pid for pid in family if _running(pid)] == []
    for run in RUNS:
        epoch = load_checkpoint(crashed / run / "checkpoint.pt").epoch
        assert seen[run] <= epoch < KILL_BASE["epochs"], (run, seen, epoch)
        assert f"protocolscope: {run}: stopped by SIGTERM: training stopped on request at " \
               f"epoch {epoch}; {crashed / run} holds epoch {epoch}, continue with --resume" \
               in lines
    rerun = subprocess.Popen(_cli(*sweep))
    for hidden, run in zip((8, 12), RUNS, strict=True):
        train(TrainConfig(**KILL_BASE, hidden=hidden), tmp_path / run, quiet=True)
    assert rerun.wait() == 0
    for run in RUNS:
        assert _without_wall(read_metrics(crashed / run / "metrics.csv")) == _without_wall(
            read_metrics(tmp_path / run / "metrics.csv"))


@linux_only
def test_a_stopping_sweep_worker_outlives_its_driver_dying_until_it_has_checkpointed():
    """A worker that got its stop signal and then the second one its driver's death sends
    (the watch thread, PR_SET_PDEATHSIG) keeps going to its checkpoint: only the grace
    timer ends it early.  (Exiting on the repeat lost the epoch whenever the driver exited
    first, which happened under load.)"""
    code = (
        "import os, signal, sys, time\n"
        "import protocolscope.training.loop\n"
        "from protocolscope.training import signals\n"
        "train = sys.modules['protocolscope.training.loop']  # the module, not the function\n"
        "train._active[0] = 1  # as inside train()\n"
        "signals.install(idle='exit', grace_s=1e6)\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "time.sleep(0.2)\n"
        "assert train._stop.is_set()\n"
        "print('still here')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0 and "still here" in done.stdout, done.stderr
