"""Random streams of one run or of a population of runs.

A single run draws everything (episodes, exploration, channel noise) from one
``torch.Generator``.  A population of S runs (:mod:`protocolscope.population`) stacks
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

#: one generator (a single run) or one per population member
Generators = torch.Generator | Sequence[torch.Generator]


def per_member(generator: Generators, x: Tensor,
               draw: Callable[[torch.Generator, Tensor], Tensor]) -> Tensor:
    """``draw(g, rows)`` for each member's block of rows of ``x``, concatenated.

    The draws are made member by member (S small calls): a generator cannot be
    batched, and exact equality with single runs needs each member's own stream.
    """
    if isinstance(generator, torch.Generator):
        return draw(generator, x)
    s = len(generator)
    require(x.shape[0] % s == 0, f"{x.shape[0]} rows do not split over {s} members")
    parts = x.split(x.shape[0] // s)
    return torch.cat([draw(g, part) for g, part in zip(generator, parts, strict=True)])


def members(generator: Generators) -> int:
    """How many runs ``generator`` drives (1 for a single generator)."""
    return 1 if isinstance(generator, torch.Generator) else len(generator)
