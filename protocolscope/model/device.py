"""Where tensors live: ``--device cpu`` (the default) or ``cuda``.

Training, evaluation, sampling and the causal interventions run inside :func:`on_device`,
PyTorch's default-device context, so every tensor a game, the DRU or the rollout
creates lands on that device without the game knowing of devices, and every random
stream is a generator on that device (:func:`generator`).  A CUDA run therefore draws
other numbers than the CPU run with the same seed; on the CPU a seed gives the same
numbers as before this module existed.  Checkpoints always hold CPU tensors and load
on the CPU (:mod:`protocolscope.runs.checkpoint`); episodes come back as NumPy arrays, which
is what every other analysis reads.
"""

from __future__ import annotations

import copy
import re
from contextlib import AbstractContextManager, nullcontext

import torch

from protocolscope.errors import require

_NAME = re.compile(r"^(cpu|cuda(:\d+)?)$")


def check_device_name(name: str) -> None:
    """A one-line error unless ``name`` is ``"cpu"``, ``"cuda"`` or ``"cuda:N"``."""
    require(isinstance(name, str) and bool(_NAME.match(name)),
            f"device must be 'cpu', 'cuda' or 'cuda:N', got {name!r}")


def resolve(name: str) -> torch.device:
    """The ``torch.device`` called ``name``; a one-line error if this machine lacks it."""
    check_device_name(name)
    device = torch.device(name)
    if device.type == "cuda":
        require(torch.cuda.is_available(),
                f"device {name!r}: this machine has no CUDA device (torch "
                f"{torch.__version__}, CUDA build: {torch.version.cuda or 'no'}); use --device cpu")
        index = device.index or 0
        require(index < torch.cuda.device_count(),
                f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def on_device(name: str | torch.device) -> AbstractContextManager:
    """A context in which new tensors default to ``name``'s device (none for the CPU)."""
    device = name if isinstance(name, torch.device) else resolve(name)
    return nullcontext() if device.type == "cpu" else torch.device(device)


def generator(seed: int) -> torch.Generator:
    """A generator seeded with ``seed`` on the current default device."""
    return torch.Generator(device=torch.get_default_device()).manual_seed(seed)


def module_device(module: torch.nn.Module) -> torch.device:
    """The device of ``module``'s first parameter (the CPU for a module without any)."""
    for p in module.parameters():
        return p.device
    return torch.device("cpu")


def network_on(net: torch.nn.Module, name: str) -> tuple[torch.nn.Module, torch.device]:
    """``net`` itself if it already lives on device ``name``, else a copy moved there;
    and that device (a one-line error if this machine lacks it)."""
    device = resolve(name)
    return (net if module_device(net) == device else copy.deepcopy(net).to(device)), device
