"""One task of a sweep, as every backend's worker trains it: skip, resume or train.

:func:`run_task` never raises: a run directory another live process holds is ``held``,
a stop signal (:mod:`protocolscope.training.signals`) ``stopped`` after its checkpoint, anything
else ``failed`` with its traceback in the run's ``error.txt``.  The result is read where
the run's files are (on a Ray node, in its scratch directory).
"""

from __future__ import annotations

import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from protocolscope.config import TrainConfig
from protocolscope.errors import ProtocolscopeError
from protocolscope.runs import rundir
from protocolscope.runs.storage import atomic_write_text
from protocolscope.sweep.summary import result_of
from protocolscope.sweep.task import RunResult, RunTask, Task
from protocolscope.training import signals

ERROR_FILE = "error.txt"


def _train_kwargs(run: RunTask) -> dict[str, object]:
    return {**run.options.train_kwargs(), "quiet": True, "progress": False}


def _guarded(work: Callable[[], tuple[str, list[str]]],
             outs: list[Path]) -> tuple[str, list[str]]:
    """Run ``work`` (it trains and returns a status and one error per run, "" for none)
    so that nothing is raised (module docstring)."""
    from protocolscope.runs.rundir import RunDirHeld
    from protocolscope.training.loop import TrainingStopped

    try:
        return work()
    except RunDirHeld as err:  # another process trains it: not a failure of this run
        return "held", [str(err)] * len(outs)
    except TrainingStopped as err:  # a signal asked this worker to stop: checkpointed
        signum = signals.received()
        text = signals.stopped_message(signum, str(err)) if signum else str(err)
        return "stopped", [text] * len(outs)
    except Exception as err:  # reported in the summary, never raised: the others go on
        message = str(err) if isinstance(err, ProtocolscopeError) else \
            f"{type(err).__name__}: {err}"
        for out in outs:
            if out.is_dir():
                try:
                    atomic_write_text(out / ERROR_FILE, traceback.format_exc())
                except ProtocolscopeError:
                    pass
        return "failed", [message] * len(outs)


def _result(run: RunTask, status: str, error: str) -> RunResult:
    """A run's line of the sweep: a finished run with an error (it diverged) failed."""
    return result_of(run.name, Path(run.out), "failed" if (status == "done" and error)
                     else status, error)


def _stopped_before(run: RunTask) -> RunResult | None:
    """A run not started because a stop signal came in (between the members of a task)."""
    signum = signals.received()
    if signum is None:
        return None
    return _result(run, "stopped", signals.stopped_message(signum, "not started"))


def run_one(run: RunTask, callbacks: Sequence[Any] = ()) -> RunResult:
    """Skip, resume or train one run of a sweep (never raises); ``callbacks`` go to
    :func:`~protocolscope.training.loop.train`."""
    from protocolscope.training.loop import train

    out = Path(run.out)
    early = _stopped_before(run)
    if early is not None:
        return early

    def work() -> tuple[str, list[str]]:
        config = TrainConfig.from_dict(run.config)
        action, error = plan_run(config, out)
        if action in ("skip", "fail"):
            return {"skip": "skipped", "fail": "failed"}[action], [error]
        train(config, out, resume=action == "resume", overwrite=action == "overwrite",
              callbacks=callbacks, **_train_kwargs(run))
        (out / ERROR_FILE).unlink(missing_ok=True)
        return "done", [""]

    status, errors = _guarded(work, [out])
    return _result(run, status, errors[0])


def run_population(task: Task, callbacks: Sequence[Any] = ()) -> list[RunResult]:
    """Train the runs of ``task`` (one config, several seeds) as one population
    (docs/population.md); a result per member, as :func:`run_one` gives.

    Members that are not all in one state (some finished, some to resume from other
    epochs) are run one by one instead.  A member that diverges is reported as failed;
    the others finish.
    """
    from protocolscope.training.loop import train_population

    members = list(task.runs)
    outs = [Path(m.out) for m in members]
    try:
        configs = [TrainConfig.from_dict(m.config) for m in members]
        plans = [plan_run(c, o)[0] for c, o in zip(configs, outs, strict=True)]
        starts = {"fresh", "overwrite"}
        same_state = set(plans) <= starts or (
            set(plans) == {"resume"} and len({_checkpoint_epoch(o) for o in outs}) == 1)
    except Exception:  # noqa: BLE001 - run_one reports whatever this was, per member
        same_state = False
    if not same_state:
        return [run_one(m) for m in members]
    early = [_stopped_before(m) for m in members]
    if early[0] is not None:
        return early  # type: ignore[return-value]

    def work() -> tuple[str, list[str]]:
        results = train_population(
            configs[0], [c.seed for c in configs], out_dirs=outs,
            resume=plans[0] == "resume", overwrite="overwrite" in plans,
            callbacks=callbacks, **_train_kwargs(members[0]))
        for out in outs:
            (out / ERROR_FILE).unlink(missing_ok=True)
        return "done", [r.extra.get("diverged", "") for r in results]

    status, errors = _guarded(work, outs)
    return [_result(m, status, e) for m, e in zip(members, errors, strict=True)]


def run_task(task: Task, callbacks: Sequence[Any] = ()) -> list[RunResult]:
    """One task of a sweep: a population or a single run (``callbacks``: training's)."""
    return (run_population(task, callbacks) if task.is_population
            else [run_one(task.runs[0], callbacks)])


def _checkpoint_epoch(out: Path) -> int | None:
    from protocolscope.runs.checkpoint import read_checkpoint_file

    try:
        return int(read_checkpoint_file(out / rundir.CHECKPOINT_FILE)["epoch"])
    except (ProtocolscopeError, KeyError, TypeError, ValueError):
        return None


def plan_run(config: TrainConfig, out: Path) -> tuple[str, str]:
    """(action, error) for a run directory: :func:`protocolscope.runs.rundir.plan`."""
    from protocolscope.runs.rundir import plan

    return plan(config, out)
