"""The run directory: who may write it.

A live process that trains, resumes or overwrites a run directory holds its lock,
``DIR/.lock``: an exclusive ``fcntl.flock`` on that file.  A second process that tries
gets one line naming the holder (:class:`RunDirHeld`); a sweep reports that run as
``held`` and goes on.

Why flock and not a pid file: the kernel drops a flock when the process that holds
it dies, by any signal, SIGKILL included, so a lock left by a killed process is
never stale: the next process simply takes it, and no pid or boot id has to be
checked (and a reused pid can never look alive).  The file itself stays, holding
the last holder's pid, host and start time for the message; it is never deleted,
because deleting a lock file races with a process that has just opened it.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

from protocolscope.errors import ProtocolscopeError
from protocolscope.storage import reason

LOCK_FILE = ".lock"

if sys.platform != "win32":
    import fcntl
else:  # pragma: no cover - no flock on Windows: the lock is a no-op there
    fcntl = None


class RunDirHeld(ProtocolscopeError):
    """Another live process holds the run directory's lock."""


class RunLock:
    """The held lock of one run directory; :meth:`release` (or ``with``) gives it back."""

    def __init__(self, directory: Path, fd: int | None) -> None:
        self.directory, self._fd = directory, fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the last descriptor drops the flock
            self._fd = None

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _holder(text: str) -> str:
    """'pid 123 on host h since T' from a lock file's contents (or a vaguer phrase)."""
    try:
        info = json.loads(text)
        return f"pid {int(info['pid'])} on {info['host']} since {info['since']}"
    except (ValueError, TypeError, KeyError):
        return "another process"


def lock_run_dir(directory: str | Path) -> RunLock:
    """Take ``directory``'s lock (the directory must exist) or raise :class:`RunDirHeld`."""
    directory = Path(directory)
    path = directory / LOCK_FILE
    if fcntl is None:  # pragma: no cover
        return RunLock(directory, None)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as err:
        raise ProtocolscopeError(f"cannot write {path}: {reason(err)}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            text = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        except OSError:
            text = ""
        os.close(fd)
        raise RunDirHeld(f"{directory} is in use by {_holder(text)} (its lock {path} is "
                         "held); wait for it to finish or stop it first") from None
    except OSError as err:  # a filesystem without locks
        os.close(fd)
        raise ProtocolscopeError(f"cannot lock {path}: {reason(err)}") from None
    info = {"pid": os.getpid(), "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    try:  # only for the message a second process prints; the flock is the lock
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
    except OSError:
        pass
    return RunLock(directory, fd)
