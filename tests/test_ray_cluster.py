"""Ray sweeps on a cluster whose nodes share no disk: every run's files come home to the
driver, and a run whose worker process or node dies is retried from the last checkpoint
that reached the driver (docs/sweeps.md, the fault table of docs/reliability.md).

The cluster is ``ray.cluster_utils.Cluster`` on this machine: a head with no CPUs for
tasks (the driver and its mailbox actor) and worker nodes of one CPU each, every node's
tasks training under the node's own scratch directory (``PROTOCOLSCOPE_SCRATCH``)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest

import protocolscope.runs.storage as storage
import protocolscope.sweep as sweep
import protocolscope.sweep.backends.ray as ray_backend
from protocolscope import TrainConfig, train
from protocolscope.errors import ProtocolscopeError
from protocolscope.runs.checkpoint import read_checkpoint_file
from protocolscope.sweep import RunMailbox, read_run_files, run_sweep, write_run_files
from protocolscope.training.loop import read_metrics, train_population

EPOCHS = 300
SPEC = f"""
name = "{{method}}_s{{seed}}"
[base]
game = "parity"
hidden = 8
epochs = {EPOCHS}
eval_every = 10
eval_episodes = 100
[grid]
method = ["dial"]
seed = [0, 1]
[[include]]
method = "rial"
seed = 0
"""
POPULATION, SINGLE = ["dial_s0", "dial_s1"], "rial_s0"


def _without_wall(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


# ------------------------------------------------------------ without Ray: the pieces


def test_the_mailbox_refuses_a_push_of_a_superseded_attempt():
    box = RunMailbox()
    box.seed("r", {"checkpoint.pt": b"old", "metrics.csv": b"h\n"})
    first, files = box.pull("r")
    assert files == {"checkpoint.pt": b"old", "metrics.csv": b"h\n"}
    assert box.push({"r": first}, {"r": {"checkpoint.pt": b"one"}})
    second, files = box.pull("r")  # a retry gets what the first attempt shipped
    assert files["checkpoint.pt"] == b"one" and second == first + 1
    assert not box.push({"r": first}, {"r": {"checkpoint.pt": b"stale"}})  # the lost worker
    assert box.push({"r": second}, {"r": {"metrics.csv": b"h\n1\n"}},
                    manifests={"r": ["metrics.csv"]})
    assert box.pull("r")[1] == {"metrics.csv": b"h\n1\n"}  # the final list prunes
    assert [name for name, _, _ in box.drain()] == ["r", "r"] and box.drain() == []


def test_a_population_push_is_taken_whole_or_not_at_all():
    box = RunMailbox()
    a, _ = box.pull("s0")
    b, _ = box.pull("s1")
    both = {"s0": {"checkpoint.pt": b"e10"}, "s1": {"checkpoint.pt": b"e10"}}
    assert box.push({"s0": a, "s1": b}, both)
    box.pull("s1")  # a newer attempt of the task took member s1: the old one is refused
    assert not box.push({"s0": a, "s1": b}, {"s0": {"checkpoint.pt": b"e20"},
                                             "s1": {"checkpoint.pt": b"e20"}})
    assert box.pull("s0")[1] == {"checkpoint.pt": b"e10"}  # s0 not taken alone either
    assert [(name, files) for name, files, _ in box.drain()] == list(both.items())


def test_run_files_travel_whole_and_the_checkpoint_is_written_last(tmp_path, monkeypatch):
    src = tmp_path / "src"
    (src / "snapshots").mkdir(parents=True)
    (src / "checkpoint.pt").write_bytes(b"ckpt")
    (src / "metrics.csv").write_bytes(b"epoch\n10\n2")  # a row half appended
    (src / "snapshots" / "epoch0000010.pt").write_bytes(b"snap")
    (src / ".lock").write_text("{}")
    (src / ".metrics.csv.abc.tmp").write_text("torn")
    files = read_run_files(src)
    assert files == {"checkpoint.pt": b"ckpt", "metrics.csv": b"epoch\n10\n",
                     "snapshots/epoch0000010.pt": b"snap"}
    assert next(iter(files)) == "checkpoint.pt"  # read first: its rows are all in the copy
    dst = tmp_path / "dst"
    (dst / "stale").mkdir(parents=True)
    (dst / "stale" / "old.txt").write_text("x")
    (dst / "error.txt").write_text("an earlier failure")
    order = []
    write = storage.atomic_write_bytes
    monkeypatch.setattr(storage, "atomic_write_bytes",
                        lambda path, data: (order.append(Path(path).name), write(path, data)))
    write_run_files(dst, files, manifest=sorted(files))
    assert order[-1] == "checkpoint.pt"
    assert read_run_files(dst) == files  # the files the task no longer has are gone
    with pytest.raises(ProtocolscopeError, match="outside its run directory"):
        write_run_files(dst, {"../escape": b"x"})
    assert not (tmp_path / "escape").exists()


def test_a_remote_task_carries_no_driver_path(tmp_path):
    task = sweep.Task(runs=tuple(sweep.RunTask(name=n, config={}, out=str(tmp_path / "out" / n))
                                 for n in ("a", "b")))
    remote = sweep._remote_task(task, "k")
    assert str(tmp_path) not in repr(remote)
    assert [(r.out, r.key) for r in remote.runs] == [("", "k"), ("", "k")]


# ------------------------------------------------------------ a cluster of three nodes


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    assert not ray.is_initialized()
    root = tmp_path_factory.mktemp("nodes")
    made = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 0, "include_dashboard": False,
        "_system_config": {"health_check_period_ms": 500,
                           "health_check_failure_threshold": 4}})
    made.scratch = {}  # node -> its scratch directory

    def add(k):
        scratch = root / f"node-{k}"
        node = made.add_node(num_cpus=1, env_vars={sweep.SCRATCH_ENV: str(scratch)})
        made.scratch[node] = scratch
        return node

    made.add = add
    add(1)
    add(2)
    ray.init(address=made.address, log_to_driver=False)
    made.wait_for_nodes()
    yield made
    ray.shutdown()
    made.shutdown()


def _driver_epoch(out: Path, name: str) -> int | None:
    try:
        return int(read_checkpoint_file(out / name / "checkpoint.pt")["epoch"])
    except (ProtocolscopeError, KeyError):
        return None


def _worker(cluster, name: str) -> tuple[object, dict] | None:
    """(node, worker.json) of the live attempt of run ``name``, as its node wrote it."""
    for node, scratch in cluster.scratch.items():
        for path in scratch.glob(f"protocolscope-*/{name}.worker.json"):
            try:
                return node, json.loads(path.read_text())
            except (OSError, ValueError):
                pass
    return None


def _wait_for_a_shipped_checkpoint(cluster, out, name, deadline):
    """Wait until a checkpoint of ``name`` before its last epoch is on the driver's disk."""
    while time.monotonic() < deadline:
        epoch = _driver_epoch(out, name)
        where = _worker(cluster, name)
        if epoch is not None and where is not None:
            assert epoch < EPOCHS, f"{name} finished before the fault could be injected"
            return epoch, where
        time.sleep(0.05)
    raise AssertionError(f"no checkpoint of {name} reached the driver in time")


def test_killed_ray_workers_lose_no_run_and_the_runs_come_home(cluster, tmp_path,
                                                               monkeypatch):
    """Two faults in one sweep of a two-seed population and a single run, one per node,
    each once a checkpoint of its run reached the driver: (1) the single run's node is
    removed (its raylet and workers killed) and its scratch directory deleted, as a lost
    machine takes its disk along; (2) the population's worker process is SIGKILLed; then
    a fresh node joins.  Every run finishes, resumed from the driver's copy, and its
    metrics.csv equals an uninterrupted run's, wall time aside."""
    monkeypatch.setattr(ray_backend, "SYNC_SECONDS", 0.3)
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC, encoding="utf-8")
    out = tmp_path / "out"
    outcome: dict = {}

    def drive():
        try:
            outcome["result"] = run_sweep(spec, out, backend="ray", workers=2, quiet=True,
                                          checkpoint_seconds=0.5)
        except BaseException as err:  # noqa: BLE001 - re-raised in the test's thread
            outcome["error"] = err

    driver = threading.Thread(target=drive, daemon=True)
    started = time.monotonic()
    driver.start()
    deadline = started + 60
    # fault 1: the single run's node dies with its disk
    lost_epoch, (lost_node, lost_worker) = _wait_for_a_shipped_checkpoint(
        cluster, out, SINGLE, deadline)
    cluster.remove_node(lost_node, allow_graceful=False)
    try:  # a lost machine's processes die at once (here a worker outlives its raylet a bit)
        os.kill(lost_worker["pid"], signal.SIGKILL)
    except ProcessLookupError:
        pass
    shutil.rmtree(cluster.scratch.pop(lost_node))
    # fault 2: SIGKILL the population's worker process
    killed_epoch, (pop_node, pop_worker) = _wait_for_a_shipped_checkpoint(
        cluster, out, POPULATION[0], deadline)
    assert lost_node is not pop_node  # one task per one-CPU node
    os.kill(pop_worker["pid"], signal.SIGKILL)
    fresh = cluster.add(3)  # a node joins: the retries may go there
    retries = {}  # run -> (node, worker.json) of its second attempt
    while driver.is_alive() and time.monotonic() < deadline:
        for name in (POPULATION[0], SINGLE):
            seen = _worker(cluster, name)
            if seen is not None and seen[1]["attempt"] == 2:
                retries[name] = seen
        time.sleep(0.05)
    driver.join(timeout=1.0)
    assert not driver.is_alive(), "the sweep did not finish in time"
    assert "error" not in outcome, outcome.get("error")
    result = outcome["result"]
    elapsed = time.monotonic() - started

    rows = {row["run"]: row for row in result.rows}
    assert {n: r["status"] for n, r in rows.items()} == dict.fromkeys(
        [*POPULATION, SINGLE], "done"), rows
    # every run's files are in the driver's directory, whole, as a finished run leaves them
    for name in [*POPULATION, SINGLE]:
        files = {p.name for p in (out / name).iterdir()}
        assert {"config.json", "run.json", "metrics.csv", "checkpoint.pt", "best.pt"} <= files
        assert not files - {"config.json", "run.json", "metrics.csv", "checkpoint.pt",
                            "best.pt", ".lock"}, files
        assert _driver_epoch(out, name) == EPOCHS
    # the retries resumed from the checkpoints that had reached the driver, the
    # population's members from one epoch, as one population again
    resumed = {}
    for name, epoch in [(POPULATION[0], killed_epoch), (POPULATION[1], killed_epoch),
                        (SINGLE, lost_epoch)]:
        record = json.loads((out / name / "run.json").read_text())
        segments = record["segments"]
        assert len(segments) == 2, (name, segments)
        assert segments[0]["resumed_from_epoch"] is None
        assert segments[1]["resumed_from_epoch"] >= epoch > 0, (name, segments, epoch)
        assert ("population" in record) == (name in POPULATION), record
        resumed[name] = segments[1]["resumed_from_epoch"]
    assert resumed[POPULATION[0]] == resumed[POPULATION[1]], resumed
    # every attempt trained in its node's scratch directory; Ray ran each task a second
    # time, the lost node's on another node; a finished run leaves no copy on its node
    assert pop_worker["attempt"] == 1 and lost_worker["attempt"] == 1
    assert set(retries) == {POPULATION[0], SINGLE}, retries
    assert retries[SINGLE][0] in (pop_node, fresh)
    assert retries[POPULATION[0]][1]["pid"] != pop_worker["pid"]
    left = [p for s in cluster.scratch.values() for p in s.rglob("*") if p.is_file()]
    killed = cluster.scratch[pop_node]  # only the killed attempt's copy may be left there
    mine = {*POPULATION, *(f"{n}.worker.json" for n in POPULATION)}
    assert all(p.is_relative_to(killed) and p.relative_to(killed).parts[1] in mine
               for p in left), left

    # an uninterrupted run of each task, in this process, writes the same metrics.csv
    cfg = TrainConfig(game="parity", hidden=8, epochs=EPOCHS, eval_every=10,
                      eval_episodes=100)
    ref = tmp_path / "ref"
    train_population(cfg, [0, 1], out_dirs=[ref / n for n in POPULATION], quiet=True,
                     checkpoint_seconds=0.5)
    train(TrainConfig(**{**cfg.to_dict(), "method": "rial"}), ref / SINGLE, quiet=True,
          checkpoint_seconds=0.5)
    for name in [*POPULATION, SINGLE]:
        got, want = (read_metrics(d / name / "metrics.csv") for d in (out, ref))
        assert [r["epoch"] for r in got] == list(range(10, EPOCHS + 1, 10))
        assert _without_wall(got) == _without_wall(want), name
    print(f"\nsweep with two faults: {elapsed:.1f} s; killed the population at epoch "
          f">= {killed_epoch}, lost the single run's node at epoch >= {lost_epoch}")


def test_a_run_held_on_the_driver_is_not_sent_and_a_rerun_skips_what_came_home(cluster,
                                                                                 tmp_path):
    """The driver locks each run directory before it sends the run: one another process
    holds is reported ``held`` at once; the others' files come home, and a rerun skips
    them and trains the one no longer held."""
    from protocolscope.runs.rundir import lock_run_dir

    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.replace(f"epochs = {EPOCHS}", "epochs = 20").replace(
        "[[include]]\nmethod = \"rial\"\nseed = 0\n", ""), encoding="utf-8")
    out = tmp_path / "out"
    (out / "dial_s1").mkdir(parents=True)
    with lock_run_dir(out / "dial_s1"):  # a second open file: flock refuses it
        first = run_sweep(spec, out, backend="ray", workers=2, quiet=True)
    assert [(r["run"], r["status"]) for r in first.rows] == [("dial_s0", "done"),
                                                            ("dial_s1", "held")]
    assert not (out / "dial_s1" / "metrics.csv").exists()
    assert _driver_epoch(out, "dial_s0") == 20
    again = run_sweep(spec, out, backend="ray", workers=2, quiet=True)
    assert [r["status"] for r in again.rows] == ["skipped", "done"]
    assert _driver_epoch(out, "dial_s1") == 20
