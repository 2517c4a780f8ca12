"""The discretise/regularise unit (DRU) of DIAL, section 5.2 of the paper.

Training (``training=True``):   m_hat = Logistic(m + N(0, sigma^2))
Execution (``training=False``): m_hat = 1{m > threshold}, threshold 0 by default.

The paper's rule is followed.  The original Lua code differs: it thresholds at 0.5
and applies the logistic in the receiver; ``threshold`` exposes the first
difference (see docs/learners.md).  With ``sigma = 0`` training is the plain
logistic (no noise), as in the paper's Figure 5 ablation.

Two options reproduce the original code's first public release: ``logistic=False``
(its 1-bit receiver had no logistic, so training sends ``m + noise``) and
``execution="continuous"`` (its test channel was never discretised: execution sends
the training channel without noise, ``Logistic(m)``, or the raw ``m`` without the
logistic).  The discrete channel sends the bits 1{m > threshold} either way: the
first release never discretised, so nothing says what a receiver without a logistic
got at a threshold.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from protocolscope.errors import require
from protocolscope.streams import Generators, per_member, randn

#: what the channel carries at execution: the paper's threshold, or the noiseless
#: training channel (the original code's first release)
EXECUTIONS = ("discrete", "continuous")


class DRU(nn.Module):
    def __init__(self, sigma: float = 2.0, threshold: float = 0.0, logistic: bool = True,
                 execution: str = "discrete") -> None:
        super().__init__()
        require(sigma >= 0, f"sigma must be >= 0, got {sigma!r}")
        require(execution in EXECUTIONS, f"execution must be one of {', '.join(EXECUTIONS)}, "
                                         f"got {execution!r}")
        self.sigma = float(sigma)
        self.threshold = float(threshold)
        self.logistic = bool(logistic)
        self.execution = execution

    def with_execution(self, execution: str) -> DRU:
        """This DRU with another execution channel (the same training channel)."""
        return DRU(self.sigma, self.threshold, self.logistic, execution)

    def forward(self, m: Tensor, training: bool, generator: Generators | None = None) -> Tensor:
        if not training:
            if self.execution == "continuous":
                return torch.sigmoid(m) if self.logistic else m
            return (m > self.threshold).to(m.dtype)
        if self.sigma == 0:
            return torch.sigmoid(m) if self.logistic else m
        return self.noisy(m, self.draw_noise(m, generator))

    def draw_noise(self, m: Tensor, generator: Generators | None = None) -> Tensor:
        """Standard normal draws of ``m``'s shape, each member's from its generator."""
        if generator is None:
            return torch.randn(m.shape, dtype=m.dtype)
        return per_member(generator, m, lambda g, x: randn(x.shape, g, dtype=x.dtype))

    def noisy(self, m: Tensor, noise: Tensor) -> Tensor:
        """The training channel with the given standard normal ``noise``:
        ``Logistic(m + sigma * noise)`` (a replay of the same draws)."""
        noisy = m + self.sigma * noise
        return torch.sigmoid(noisy) if self.logistic else noisy

    def extra_repr(self) -> str:
        return (f"sigma={self.sigma}, threshold={self.threshold}, logistic={self.logistic}, "
                f"execution={self.execution}")
