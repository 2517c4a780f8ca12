"""Random streams of one run or of a population of runs.

A single run draws everything (episodes, exploration, channel noise) from one
``torch.Generator``.  A population of S runs (:mod:`protocolscope.model.population`) stacks
its members' episodes member-major (rows ``k*B .. (k+1)*B - 1`` are member k's) and
keeps one generator per member, so that member k draws exactly the numbers that the
single run with the same seed draws, in the same order.  :func:`per_member` is the
one place that splits a draw by member; with a single generator it is the plain draw.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from protocolscope.errors import require


class Tape:
    """A run's random numbers of one epoch, drawn ahead: what its generator would give.

    A compiled epoch (:mod:`protocolscope.training.compiled`) cannot call a ``torch.Generator``
    inside its graph and keep eager's numbers, so the epoch's draws are made before it,
    from the run's generator in the order eager makes them, and handed in as tensors.
    :func:`rand` and :func:`randn` given a tape return its next tensor.  With
    ``record`` the tape draws from ``record`` (a generator) instead and notes each
    draw's kind and shape: that list is the plan :func:`draw_plan` replays.
    """

    def __init__(self, tensors: Sequence[Tensor] = (), record: torch.Generator | None = None
                 ) -> None:
        self.tensors, self.record = list(tensors), record
        self.plan: list[tuple[str, tuple[int, ...], torch.dtype]] = []
        self.cursor = 0

    def draw(self, kind: str, shape: Sequence[int], dtype: torch.dtype | None) -> Tensor:
        if self.record is not None:
            dtype = dtype or torch.get_default_dtype()
            self.plan.append((kind, tuple(shape), dtype))
            return _DRAWS[kind](tuple(shape), generator=self.record, dtype=dtype)
        x = self.tensors[self.cursor]
        self.cursor += 1
        return x


_DRAWS = {"rand": torch.rand, "randn": torch.randn}

#: one generator (a single run) or one per population member (or their tapes: Tape)
Generators = torch.Generator | Tape | Sequence[torch.Generator | Tape]


def rand(shape: Sequence[int], generator: torch.Generator | Tape,
         dtype: torch.dtype | None = None) -> Tensor:
    """``torch.rand(shape, generator=generator)``, or a :class:`Tape`'s next draw."""
    if isinstance(generator, Tape):
        return generator.draw("rand", shape, dtype)
    return torch.rand(shape, generator=generator, dtype=dtype)


def randn(shape: Sequence[int], generator: torch.Generator | Tape,
          dtype: torch.dtype | None = None) -> Tensor:
    """``torch.randn(shape, generator=generator)``, or a :class:`Tape`'s next draw."""
    if isinstance(generator, Tape):
        return generator.draw("randn", shape, dtype)
    return torch.randn(shape, generator=generator, dtype=dtype)


def draw_plan(plan: Sequence[tuple[str, tuple[int, ...], torch.dtype]],
              generator: torch.Generator) -> list[Tensor]:
    """The draws of a recorded :attr:`Tape.plan`, made now from ``generator`` in order."""
    return [_DRAWS[kind](shape, generator=generator, dtype=dtype)
            for kind, shape, dtype in plan]


def per_member(generator: Generators, x: Tensor,
               draw: Callable[[torch.Generator, Tensor], Tensor]) -> Tensor:
    """``draw(g, rows)`` for each member's block of rows of ``x``, concatenated.

    The draws are made member by member (S small calls): a generator cannot be
    batched, and exact equality with single runs needs each member's own stream.
    """
    if isinstance(generator, (torch.Generator, Tape)):
        return draw(generator, x)
    s = len(generator)
    require(x.shape[0] % s == 0, f"{x.shape[0]} rows do not split over {s} members")
    parts = x.split(x.shape[0] // s)
    return torch.cat([draw(g, part) for g, part in zip(generator, parts, strict=True)])


def members(generator: Generators) -> int:
    """How many runs ``generator`` drives (1 for a single generator)."""
    return 1 if isinstance(generator, (torch.Generator, Tape)) else len(generator)
