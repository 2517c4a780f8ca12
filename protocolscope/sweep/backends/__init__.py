"""The sweep backends, by name: the CLI's ``--backend`` choices come from here.

Each implements :class:`~protocolscope.sweep.backends.base.Backend`: ``local`` (a
process pool, :mod:`.local`), ``ray`` (:mod:`.ray`), ``slurm`` (:mod:`.slurm`).  The
optional packages (Ray, submitit) are imported only when their backend runs.
"""

from __future__ import annotations

from protocolscope.errors import require
from protocolscope.sweep.backends.base import STATES, Backend, BackendContext
from protocolscope.sweep.backends.local import LocalBackend
from protocolscope.sweep.backends.ray import RayBackend
from protocolscope.sweep.backends.slurm import SlurmBackend
from protocolscope.sweep.slurm_options import SlurmOptions

#: name -> backend class, the default first
BACKENDS: dict[str, type[Backend]] = {cls.name: cls for cls in (LocalBackend, RayBackend,
                                                                 SlurmBackend)}
DEFAULT_BACKEND = next(iter(BACKENDS))


def backend_class(name: str) -> type[Backend]:
    """The backend called ``name`` (one line listing the choices for another name)."""
    require(name in BACKENDS, f"unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")
    return BACKENDS[name]


__all__ = ["BACKENDS", "DEFAULT_BACKEND", "STATES", "Backend", "BackendContext",
           "LocalBackend", "RayBackend", "SlurmBackend", "SlurmOptions", "backend_class"]
