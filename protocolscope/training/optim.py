"""Optimisers of the original code that PyTorch does not have.

:class:`Graves` is the "RMSProp with momentum" of Graves (2013), *Generating Sequences
With Recurrent Neural Networks*, eq. 38-41 without the heavy-ball term, as the first
public release of the original Lua code ran it for the MNIST games (``optim.rmspropm``):

    n  <- d n + (1 - d) g^2
    gb <- d gb + (1 - d) g
    x  <- x - lr g / sqrt(n - gb^2 + eps)

Both running averages start at zero.  With ``eps = 0.01`` *inside* the square root
and per-parameter gradients of ~1e-4, the denominator is ~0.1, so a step is ~10 lr g:
100 to 1000 times smaller than ``torch.optim.RMSprop``'s ``lr g / (sqrt(n) + 1e-8)``
(docs/learners.md).  PyTorch's ``RMSprop(momentum=0.95)`` is a different algorithm.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor

from protocolscope.errors import require


class Graves(torch.optim.Optimizer):
    """Graves (2013) RMSProp: centred second moment, epsilon inside the root.

    Parameters
    ----------
    params : iterable of tensors or parameter groups
    lr : float
        Learning rate.
    decay : float
        Decay of both running averages (the original code: 0.95).
    eps : float
        Added to the centred second moment inside the square root (the original: 0.01).
    """

    def __init__(self, params: Iterable[Tensor], lr: float = 5e-4, decay: float = 0.95,
                 eps: float = 0.01) -> None:
        require(lr > 0, f"lr must be > 0, got {lr!r}")
        require(0 <= decay < 1, f"graves decay must be in [0, 1), got {decay!r}")
        require(eps > 0, f"graves eps must be > 0, got {eps!r}")
        super().__init__(params, {"lr": lr, "decay": decay, "eps": eps})

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            lr, d, eps = group["lr"], group["decay"], group["eps"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                g = p.grad
                state = self.state[p]
                if not state:
                    state["square_avg"] = torch.zeros_like(p)
                    state["grad_avg"] = torch.zeros_like(p)
                n, gb = state["square_avg"], state["grad_avg"]
                n.mul_(d).addcmul_(g, g, value=1 - d)
                gb.mul_(d).add_(g, alpha=1 - d)
                # n - gb^2 >= 0 in exact arithmetic (a variance); eps > 0 keeps the root real
                denom = n.addcmul(gb, gb, value=-1).clamp_(min=0).add_(eps).sqrt_()
                p.addcdiv_(g, denom, value=-lr)
        return loss
