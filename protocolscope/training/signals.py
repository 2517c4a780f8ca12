"""Stop signals: a signalled process checkpoints its epoch, then exits with 128 + signum.

``protocolscope train``, the local sweep workers and the Slurm tasks catch
:data:`STOP_SIGNALS` (SIGTERM: Slurm's preemption and ``kill``; SIGINT: Ctrl-C;
SIGUSR1: a signal asked for before a time limit, ``sbatch --signal=USR1@90``).  While a
:func:`protocolscope.training.loop.train` call runs in the process, the handler asks it to stop
(:func:`protocolscope.training.loop.request_stop`): it finishes its current epoch, writes
``checkpoint.pt`` atomically, releases the run directory's lock and raises
:class:`~protocolscope.training.loop.TrainingStopped`; the caller then exits with
:func:`exit_status`.  With no training in progress there is nothing to save, and the
process exits at once (``idle="exit"``) or gets :class:`Interrupted` raised
(``idle="raise"``, the CLI).  A second signal exits at once.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from typing import Any

#: the signals that stop a run after a checkpoint (where the platform has them)
STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    getattr(signal, name) for name in ("SIGTERM", "SIGINT", "SIGUSR1") if hasattr(signal, name))
_received: list[int] = []  # the signals received since install(), in order


class Interrupted(BaseException):
    """A stop signal arrived while no training was in progress (nothing to checkpoint)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def signal_name(signum: int) -> str:
    """``SIGTERM`` for 15."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def received() -> int | None:
    """The first stop signal received since :func:`install`, None if none."""
    return _received[0] if _received else None


def exit_status() -> int | None:
    """The conventional exit status of a process stopped by :func:`received`: 128 + signum."""
    signum = received()
    return None if signum is None else 128 + signum


def install(idle: str = "raise", grace_s: float | None = None,
            signals: tuple[int, ...] = STOP_SIGNALS) -> Callable[[], None]:
    """Catch ``signals`` in this process (the main thread); returns a function that puts
    the previous handlers back.

    Parameters
    ----------
    idle : {"raise", "exit"}
        What a signal does while no training runs: raise :class:`Interrupted` in the main
        thread, or ``os._exit(128 + signum)``.
    grace_s : float, optional
        Exit (``os._exit``) this many seconds after the signal even if the epoch has not
        finished: a sweep worker must never outlive its driver by much.

    Called outside the main thread (where Python allows no handler) it changes nothing.
    signals : tuple of int
        The signals to catch.
    """
    if idle not in ("raise", "exit"):
        raise ValueError(f"idle must be 'raise' or 'exit', got {idle!r}")
    if threading.current_thread() is not threading.main_thread():
        return lambda: None  # only the main thread may set handlers: leave them as they are
    _received.clear()

    def handler(signum: int, frame: Any) -> None:
        from protocolscope.training.loop import is_training, request_stop

        first = not _received
        _received.append(signum)
        status = 128 + _received[0]
        if not first:
            if grace_s is not None:
                # a sweep worker already stopping: the repeat is its driver dying (the
                # watch thread, PR_SET_PDEATHSIG), not a person asking twice; the grace
                # timer bounds the wait.  Exiting here lost the epoch's checkpoint whenever
                # the driver exited before the worker had written it (seen under load)
                return
            os._exit(status)  # asked twice: stop now (the kernel drops the locks)
        if not is_training():
            if idle == "exit":
                os._exit(status)
            raise Interrupted(signum)
        request_stop()  # the caller exits once the run has checkpointed
        if grace_s is not None:
            timer = threading.Timer(grace_s, os._exit, args=(status,))
            timer.daemon = True
            timer.start()

    previous = {sig: signal.signal(sig, handler) for sig in signals}

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore


def stopped_message(signum: int, detail: str) -> str:
    """The one line a stopped process prints: ``stopped by SIGTERM: <detail>``."""
    return f"stopped by {signal_name(signum)}: {detail}"
