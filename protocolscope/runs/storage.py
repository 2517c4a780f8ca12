"""Crash-safe files: every write goes to a temporary file in the same directory,
is flushed and fsync'ed, then ``os.replace``'d over the target, so a kill at any
instant leaves either the old file or the new one, never a torn one."""

from __future__ import annotations

import io
import os
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any

from protocolscope.errors import ProtocolscopeError, require

#: characters of a target's name kept in its temporary file's name (names may be 255 bytes)
_TMP_NAME_KEEP = 100


def reason(err: OSError) -> str:
    """The short text of an OS error ("No space left on device"), for a one-line message."""
    return err.strerror or str(err) or type(err).__name__


def _write_fd(fd: int, data: bytes) -> None:
    """Write ``data`` to ``fd`` and fsync it (one function, so tests can make the disk full)."""
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically; any OS error is one line naming ``path``
    and leaves no temporary file behind."""
    path = Path(path)
    # the temporary name is the target's plus 14 characters: a long (but legal) target name
    # would make it too long for the filesystem, so only a prefix of the name is kept
    prefix = f".{path.name[:_TMP_NAME_KEEP]}."
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise ProtocolscopeError(f"cannot write {path}: {reason(err)}") from None
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual mode
        _write_fd(fd, data)
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise ProtocolscopeError(f"cannot write {path}: {reason(err)}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def append_line(path: str | Path, line: str) -> None:
    """Append one whole line to ``path`` in one ``write`` and fsync it.

    If the write fails (disk full, quota) the file is truncated back to its old length,
    so no torn line is left, and the error is one line naming ``path``.
    """
    path = Path(path)
    data = line.encode("utf-8")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
    except OSError as err:
        raise ProtocolscopeError(f"cannot write {path}: {reason(err)}") from None
    size = os.fstat(fd).st_size
    try:
        _write_fd(fd, data)
    except OSError as err:
        try:
            os.truncate(path, size)
        except OSError:
            pass  # read_metrics drops a torn last line anyway
        raise ProtocolscopeError(f"cannot write {path}: {reason(err)}") from None


def check_writable(path: str | Path) -> None:
    """Fail now, with one line naming ``path``, if :func:`atomic_write_bytes` could not
    write it (missing or non-directory parent, permissions, read-only filesystem, a name
    too long); called before work whose result would otherwise be lost at the end."""
    path = Path(path)
    try:
        is_dir = path.is_dir()
    except OSError:  # e.g. a name too long: reported below
        is_dir = False
    require(not is_dir, f"cannot write {path}: Is a directory")
    try:
        limit = os.pathconf(path.parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = 255
    require(len(os.fsencode(path.name)) <= limit, f"cannot write {path}: File name too long")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:_TMP_NAME_KEEP]}.", suffix=".tmp",
                                   dir=path.parent)
    except OSError as err:
        raise ProtocolscopeError(f"cannot write {path}: {reason(err)}") from None
    os.close(fd)
    os.unlink(tmp)


def atomic_save_figure(fig: Any, path: str | Path, **kwargs: Any) -> None:
    """Render a matplotlib figure (format from the file name) and write it atomically."""
    path = Path(path)
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format=path.suffix.lstrip(".").lower() or "png", **kwargs)
    except ValueError as err:  # an unknown format
        raise ProtocolscopeError(f"cannot write {path}: {err}") from None
    atomic_write_bytes(path, buf.getvalue())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_torch_save(path: str | Path, obj: Any) -> None:
    import torch  # here, not above: the episode record imports this module, numpy only

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


@lru_cache(maxsize=1)
def cpu_kind() -> str:
    """The CPU vendor and the vector width torch's kernels use here ("GenuineIntel
    AVX512"): runs agree bit for bit only on the same kind (docs/learners.md)."""
    import torch

    vendor = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("vendor_id"):
                vendor = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{vendor} {torch.backends.cpu.get_cpu_capability()}"


@lru_cache(maxsize=1)
def git_revision() -> str:
    """The git revision of the protocolscope source tree, or "unknown"."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("+dirty" if dirty.strip() else "")
