"""Running scale of Q-values for the policy loss (paper §3.3; spec §2.7)."""

from __future__ import annotations

import torch
from torch import nn


class RunningScale(nn.Module):
    """EMA of the 5th-95th percentile range of a batch of values, clamped below at 1.

    ``value`` is a buffer, so it travels with ``state_dict`` (the reference did not save it; we do, so that
    resumed and finetuned runs keep their Q scale).
    """

    # Buffers registered in __init__ (declared here for the type checker: nn.Module attributes are untyped).
    value: torch.Tensor
    percentiles: torch.Tensor

    def __init__(self, tau: float) -> None:
        super().__init__()
        self.tau = tau
        self.register_buffer("value", torch.ones(1))
        self.register_buffer("percentiles", torch.tensor([5.0, 95.0]))

    def _percentile(self, x: torch.Tensor) -> torch.Tensor:
        """Linear-interpolated percentiles of x (B, 1) along dim 0 -> (2, 1)."""
        x = x.float().flatten(1)
        x_sorted, _ = torch.sort(x, dim=0)
        n = x.shape[0]
        pos = self.percentiles * (n - 1) / 100
        lo = pos.floor().long()
        hi = (lo + 1).clamp(max=n - 1)
        w = (pos - lo.float()).unsqueeze(1)
        return x_sorted[lo] * (1 - w) + x_sorted[hi] * w

    @torch.no_grad()
    def next_value(self, x: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """The scale after observing x (B, 1), starting from ``value`` (1,); pure, so it can run in compiled code."""
        p = self._percentile(x)
        new = (p[1] - p[0]).clamp(min=1.0)
        return torch.lerp(value, new.view(1), self.tau)
