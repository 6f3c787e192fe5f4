"""Pure tensor math of TD-MPC2, with explicit scalar arguments (no config objects).

Discrete regression: scalars (rewards, values) are predicted as logits over ``num_bins`` bins that are evenly
spaced in symlog space on [vmin, vmax] (paper §3 "Discrete regression", spec §2.2).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

LOG_SQRT_2PI = 0.9189385175704956  # 0.5 * ln(2 pi)


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * log(1 + |x|)."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    """Inverse of symlog: sign(x) * (exp(|x|) - 1)."""
    return torch.sign(x) * torch.expm1(x.abs())


def two_hot(x: torch.Tensor, num_bins: int, vmin: float, vmax: float) -> torch.Tensor:
    """Two-hot encoding of scalars in symlog space.

    Args:
        x: (..., 1) scalars.
    Returns:
        (..., num_bins) weights summing to 1: ``1 - off`` at the lower neighbour bin and ``off`` at the upper one.
    """
    bin_size = (vmax - vmin) / (num_bins - 1)
    s = symlog(x).clamp(vmin, vmax)
    pos = (s - vmin) / bin_size
    # NaN (a NaN reward or TD target) would become an out-of-range index and crash the scatter (CPU) or assert on
    # the device: index bin 0 instead and let the NaN flow into the loss, where the trainer's check names it.
    idx = torch.nan_to_num(pos.floor(), nan=0.0).clamp(0, num_bins - 1)
    off = pos - idx
    idx = idx.long()
    out = torch.zeros(*x.shape[:-1], num_bins, device=x.device, dtype=x.dtype)
    out.scatter_(-1, idx, 1 - off)
    # The reference wraps the upper neighbour of the last bin to bin 0 (modulo); the clamp makes off == 0 there,
    # so scatter_add into the wrapped index adds exactly zero. We keep the modulo for bit-faithfulness.
    out.scatter_add_(-1, (idx + 1) % num_bins, off)
    return out


def bin_values(num_bins: int, vmin: float, vmax: float, device: torch.device | None = None) -> torch.Tensor:
    """(num_bins,) bin centres in symlog space."""
    return torch.linspace(vmin, vmax, num_bins, device=device)


def two_hot_inv(logits: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Decode logits (..., K) to scalars (..., 1): symexp of the expected bin under softmax (spec §2.2: not the
    expected symexp)."""
    probs = F.softmax(logits.float(), dim=-1)
    return symexp((probs * bins).sum(-1, keepdim=True))


def soft_ce(logits: torch.Tensor, target: torch.Tensor, num_bins: int, vmin: float, vmax: float) -> torch.Tensor:
    """Cross-entropy between predicted logits (..., K) and the two-hot encoding of target scalars (..., 1).

    Returns:
        (..., 1) losses.
    """
    log_pred = F.log_softmax(logits.float(), dim=-1)
    target = two_hot(target.float(), num_bins, vmin, vmax)
    return -(target * log_pred).sum(-1, keepdim=True)


def gaussian_logprob(eps: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """Log-density of ``mean + eps * std`` under N(mean, std), summed over the last dim: (..., A) -> (..., 1).
    The constant 0.5 ln(2 pi) is counted once per dimension (spec §2.3)."""
    return (-0.5 * eps.pow(2) - log_std - LOG_SQRT_2PI).sum(-1, keepdim=True)


def squash(mean: torch.Tensor, action: torch.Tensor, log_prob: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """tanh squashing with the change-of-variables correction of the log-probability."""
    mean = torch.tanh(mean)
    action = torch.tanh(action)
    log_prob = log_prob - torch.log(F.relu(1 - action.pow(2)) + 1e-6).sum(-1, keepdim=True)
    return mean, action, log_prob


def log_std_from_raw(raw: torch.Tensor, log_std_min: float, log_std_max: float) -> torch.Tensor:
    """Map an unbounded network output to [log_std_min, log_std_max] with a tanh (initial std ~ e^-4, spec §8.10)."""
    return log_std_min + 0.5 * (log_std_max - log_std_min) * (torch.tanh(raw) + 1)


def gumbel_argmax(log_weights: torch.Tensor, dim: int = -1, generator: torch.Generator | None = None) -> torch.Tensor:
    """Sample an index in proportion to exp(log_weights) without a host sync (Gumbel-max trick)."""
    u = torch.rand(log_weights.shape, device=log_weights.device, generator=generator).clamp_(1e-20, 1.0)
    return (log_weights - torch.log(-torch.log(u))).argmax(dim)
