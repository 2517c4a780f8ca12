"""Peak memory of a training run, estimated before it starts.

:func:`estimate_memory` adds up what one training run keeps in memory on top of the
Python process it starts in: the online and target networks, the gradients and the
optimiser state, the activations saved for backward (about T steps x B episodes x
n agents x H hidden floats times a constant), the images of the MNIST games, and the
greedy evaluation batch.  :func:`check_memory` refuses a configuration whose estimate
exceeds the memory the machine has available, before anything is written, so a typo
like ``--batch-size 10000000`` fails in a second instead of swapping the machine to
a halt or being killed by the OOM killer hours into a sweep.

Runs that share a machine share its memory: :func:`check_held_at_once` refuses a set of
runs held at once (a local pool's workers, a Slurm task's population) whose estimates
add up to more than the memory they have.  Inside a Slurm job that memory is also
bounded by the job's allocation (``SLURM_MEM_PER_NODE``, :func:`slurm_allocation`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from protocolscope.errors import ProtocolscopeError, require

if TYPE_CHECKING:
    from protocolscope.config import TrainConfig

FLOAT = 4  # bytes of a float32
# Why these constants: `python analysis/bench/measure_memory.py` measures the peak RSS above
# the RSS before training (VmHWM after clearing it through /proc/self/clear_refs) of two
# training epochs and one evaluation, torch 2.x on an "Intel(R) Xeon(R) Processor"
# (2 cores), per saved float (T*B*n*H*4 bytes):
#   switch n=3 (T=6) H=128:   B=2048  596 MB -> 33.1;  B=8192  2189 MB -> 30.4
#   switch n=4 (T=10) H=256:  B=4096  4705 MB -> 29.4
#   switch n=3 RIAL / -NS:    B=4096  1137 / 1119 MB -> 31.6 / 31.1
#   parity (T=2) H=128 / 512: B=16384 1168 MB -> 36.5;  B=4096 1248 MB -> 39.0
# so 36 per float (with the parameter copies the parity runs come out within 1 %, the
# switch runs 15-25 % over).  The MNIST games also keep per-episode activations of the
# image network, about 54 x B*n*H floats, and the images, 2 x B*n*C*28*28 floats
# (multi-step T=2 and T=5, H=64 and 128, B=2048 and 4096: 405-482 MB measured;
# colour-digit: 448-526 MB; the estimate is 20-30 % over).  Evaluation runs without
# autograd: switch B=32 with 65,536 evaluation episodes peaked at 1,609 MB, multi-step
# with 32,768 at 898 MB; 4 per T*E*n*H float plus the images covers both.  A fixed
# 32 MB covers allocator arenas and small batches (switch B=32: 23 MB measured).
ACTIVATION_FLOATS = 36
IMAGE_NET_FLOATS = 54
IMAGE_COPIES = 2
EVAL_FLOATS = 4
OVERHEAD_BYTES = 32 * 2**20
#: copies of the parameters: online net, target net, gradients, two optimiser buffers
#: (RMSProp's square average and momentum; Adam's two moments)
PARAMETER_COPIES = 5


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a run needs on top of its process: ``total`` and its parts."""

    parameters: int  # number of parameters of the C-Net (all agents)
    state_bytes: int  # networks, gradients, optimiser state
    train_bytes: int  # activations and inputs of one training batch
    eval_bytes: int  # one greedy evaluation batch (not at the same time as training)
    total: int


def parameter_count(config: TrainConfig) -> int:
    """Parameters of the C-Net of ``config``, counted without allocating them."""
    import torch

    from protocolscope.model.network import build_network

    game = config.make_game()
    h = config.hidden
    obs = int(math.prod(game.obs_shape)) if game.obs_kind == "image" else 0
    groups = 1 if config.share_parameters else game.n_agents
    rough = groups * (2 * 6 * h * h + 3 * h * h + obs * h)  # two GRUs, the MLPs, TaskNet
    # Why two ways: the first network built on the meta device costs torch ~0.4 s of
    # setup, a real small one ~2 ms; only a huge one (where allocating it is the very
    # thing to avoid) is built on the meta device.  fork_rng: building draws weights from
    # torch's global generator, which must not move.
    try:
        with torch.random.fork_rng(devices=[]):
            if rough * FLOAT < 64 * 2**20:
                net = build_network(config, game)
            else:
                with torch.device("meta"):  # shapes only: nothing is allocated
                    net = build_network(config, game)
        return sum(p.numel() for p in net.parameters())
    except Exception:  # the network code changed under us: the rough count of its layers
        return rough


def estimate_memory(config: TrainConfig) -> MemoryEstimate:
    """Estimated peak memory of training ``config`` (see the constants above)."""
    game = config.make_game()
    t, b, n, h = game.n_steps, config.batch_size, game.n_agents, config.hidden
    e = max(config.eval_episodes, config.validation_episodes)  # one after the other
    params = parameter_count(config)
    state = PARAMETER_COPIES * params * FLOAT
    train = ACTIVATION_FLOATS * t * b * n * h * FLOAT
    evaluation = EVAL_FLOATS * t * e * n * h * FLOAT
    if game.obs_kind == "image":
        pixels = int(math.prod(game.obs_shape))
        train += (IMAGE_NET_FLOATS * h + IMAGE_COPIES * pixels) * b * n * FLOAT
        evaluation += IMAGE_COPIES * pixels * e * n * FLOAT  # no autograd: no image-net term
    total = OVERHEAD_BYTES + state + max(train, evaluation)
    return MemoryEstimate(parameters=params, state_bytes=state, train_bytes=train,
                          eval_bytes=evaluation, total=total)


def _cgroup_room() -> int | None:
    """Bytes left under this process's cgroup (v2) memory limit, or None if unlimited."""
    try:
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            if line.startswith("0::"):
                base = Path("/sys/fs/cgroup") / line[3:].lstrip("/")
                limit = (base / "memory.max").read_text().strip()
                if limit == "max":
                    return None
                return int(limit) - int((base / "memory.current").read_text())
    except (OSError, ValueError):
        return None
    return None


def parse_mem(text: str | int) -> int:
    """Bytes of a Slurm memory size: ``4G``, ``500M``, ``1T``, ``2048`` (megabytes)."""
    units = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
    raw = str(text).strip().upper()
    unit = raw[-1] if raw and raw[-1] in units else "M"
    number = raw[:-1] if raw and raw[-1] in units else raw
    require(number.isdigit() and int(number) > 0,
            f"memory must be a size such as 4G, 500M or 2048 (megabytes), got {text!r}")
    return int(number) * units[unit]


def _own_rss() -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def slurm_allocation(environ: dict[str, str] | None = None) -> int | None:
    """Bytes left of this Slurm job's memory allocation (``SLURM_MEM_PER_NODE``, else
    ``SLURM_MEM_PER_CPU`` x ``SLURM_CPUS_ON_NODE``, in megabytes) less what this process
    holds already; None outside a job or without a memory request."""
    env = os.environ if environ is None else environ
    try:
        if env.get("SLURM_MEM_PER_NODE"):
            total = int(env["SLURM_MEM_PER_NODE"]) * 2**20
        elif env.get("SLURM_MEM_PER_CPU"):
            total = int(env["SLURM_MEM_PER_CPU"]) * int(env.get("SLURM_CPUS_ON_NODE", "1")) \
                * 2**20
        else:
            return None
    except ValueError:
        return None
    return max(0, total - _own_rss())


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation now (None: unknown).

    ``MemAvailable`` of /proc/meminfo (free memory plus reclaimable caches), else
    ``os.sysconf`` free pages; the smallest of that, the room under a container's
    cgroup limit and, in a Slurm job, what is left of the job's allocation.
    """
    room = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                room = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        room = None
    if room is None:
        try:
            room = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, AttributeError):
            room = None
    for bound in (_cgroup_room(), slurm_allocation()):
        if bound is not None:
            room = bound if room is None else min(room, bound)
    return room


def _gb(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"


def check_memory(config: TrainConfig, force: bool = False,
                 members: int = 1) -> MemoryEstimate:
    """Refuse ``config`` (one line with the estimate and the limit) when its estimated
    peak memory exceeds :func:`available_memory`; ``force`` skips the refusal.
    ``members``: a population of that many runs needs that many times the memory."""
    estimate = estimate_memory(config)
    limit = available_memory()
    if not force and limit is not None:
        need = estimate.total * members
        runs = f" for {members} runs" if members > 1 else ""
        require(need <= limit,
                f"this configuration needs about {_gb(need)} of memory{runs} "
                f"(batch_size {config.batch_size}, hidden {config.hidden}, eval_episodes "
                f"{config.eval_episodes}) but {_gb(limit)} is available; use a smaller "
                "one, or --force (force=True) to try anyway")
    return estimate


def check_held_at_once(needs: list[tuple[str, int]], limit: int | None, where: str,
                       force: bool = False) -> int:
    """Refuse the tasks of ``needs`` (name, estimated bytes), held at once, when their sum
    exceeds ``limit`` bytes (None: unknown, no check); ``force`` skips the refusal.

    Returns the sum.  The message names the sum, the largest tasks and the limit, e.g.
    ``the 2 tasks held at once on 2 local workers need about 3.1 GiB of memory (a 2.0 GiB,
    b 1.1 GiB) but 2.5 GiB is available; ...``.
    """
    total = sum(need for _, need in needs)
    if force or limit is None or total <= limit:
        return total
    largest = sorted(needs, key=lambda item: -item[1])
    parts = ", ".join(f"{name} {_gb(need)}" for name, need in largest[:3])
    more = f", and {len(needs) - 3} more" if len(needs) > 3 else ""
    raise ProtocolscopeError(
        f"the {len(needs)} task{'s' if len(needs) > 1 else ''} held at once {where} "
        f"need{'' if len(needs) > 1 else 's'} about {_gb(total)} of memory "
        f"({parts}{more}) but {_gb(limit)} is available; "
        "run fewer at a time (--workers) or smaller ones, or --force to try anyway")
