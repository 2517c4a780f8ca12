"""The discretise/regularise unit (DRU) of DIAL, section 5.2 of the paper.

Training (``training=True``):   m_hat = Logistic(m + N(0, sigma^2))
Execution (``training=False``): m_hat = 1{m > threshold}, threshold 0 by default.

The paper's rule is followed.  The original Lua code differs: it thresholds at 0.5
and applies the logistic in the receiver; ``threshold`` exposes the first
difference (see docs/learners.md).  With ``sigma = 0`` training is the plain
logistic (no noise), as in the paper's Figure 5 ablation.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from protocolscope.errors import require
from protocolscope.streams import Generators, per_member


class DRU(nn.Module):
    def __init__(self, sigma: float = 2.0, threshold: float = 0.0) -> None:
        super().__init__()
        require(sigma >= 0, f"sigma must be >= 0, got {sigma!r}")
        self.sigma = float(sigma)
        self.threshold = float(threshold)

    def forward(self, m: Tensor, training: bool, generator: Generators | None = None) -> Tensor:
        if not training:
            return (m > self.threshold).to(m.dtype)
        if self.sigma == 0:
            return torch.sigmoid(m)
        if generator is None:
            noise = torch.randn(m.shape, dtype=m.dtype)
        else:
            noise = per_member(generator, m,
                               lambda g, x: torch.randn(x.shape, generator=g, dtype=x.dtype))
        return torch.sigmoid(m + self.sigma * noise)

    def extra_repr(self) -> str:
        return f"sigma={self.sigma}, threshold={self.threshold}"
