"""The implicit (decoder-free) world model of TD-MPC2 (paper Eq. 3; spec §2.1-2.4).

Components: encoder h, latent dynamics d, reward R, (termination, episodic tasks only), policy prior p and an
ensemble of Q-functions with an EMA target copy; in multitask runs a learnable task embedding (max-norm 1) is
concatenated to the inputs of every component and padded action dimensions are masked.
"""

from __future__ import annotations

import copy
from typing import Any, Literal, TypeVar

import torch
import torch.nn.functional as F
from torch import nn

from . import kernels
from . import math as tmath
from .config import Config
from .nn import (
    Ensemble,
    EnsembleLinear,
    NormedLinear,
    ShiftAug,
    SimNorm,
    conv_encoder,
    count_parameters,
    mlp,
    use_fused_kernel,
    weight_init,
)

_Layer = TypeVar("_Layer", bound=nn.Module)


def _layer(layers: nn.Sequential | nn.ModuleList, i: int, kind: type[_Layer]) -> _Layer:
    """``layers[i]``, checked to be a ``kind`` (indexing a Sequential or ModuleList gives a plain Module)."""
    layer = layers[i]
    if not isinstance(layer, kind):
        raise TypeError(f"layer {i} is a {type(layer).__name__}, expected a {kind.__name__}")
    return layer


class WorldModel(nn.Module):
    """TD-MPC2 world model.

    Args:
        cfg: run configuration (architecture keys, num_bins, log-std range, model sizes already applied).
        obs_shape: shape of one observation, e.g. (5,) for state or (9, 64, 64) for stacked RGB frames.
        action_dim: action dimension A (the padded maximum in multitask runs).
        action_dims: per-task true action dims (multitask only) used to build the action masks.
        episodic: build the termination head.
    """

    # Buffers registered in __init__ (declared for the type checker; action_masks exists in multitask models only).
    bins: torch.Tensor
    action_masks: torch.Tensor

    def __init__(
        self,
        cfg: Config,
        obs_shape: tuple[int, ...],
        action_dim: int,
        action_dims: list[int] | None = None,
        episodic: bool = False,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.obs_shape = tuple(obs_shape)
        self.action_dim = action_dim
        self.episodic = episodic
        self.multitask = action_dims is not None
        self.task_dim = cfg.effective_task_dim if self.multitask else 0
        t, a, z, h = self.task_dim, action_dim, cfg.latent_dim, cfg.mlp_dim
        if action_dims is not None:
            self.task_emb = nn.Embedding(len(action_dims), t, max_norm=1)
            masks = torch.zeros(len(action_dims), action_dim)
            for i, dim in enumerate(action_dims):
                masks[i, :dim] = 1.0
            self.register_buffer("action_masks", masks)
        if cfg.obs == "rgb":
            self.encoder = conv_encoder(self.obs_shape, cfg.num_channels, cfg.simnorm_dim)
        else:
            enc_hidden = max(cfg.num_enc_layers - 1, 1) * [cfg.enc_dim]
            self.encoder = mlp(self.obs_shape[0] + t, enc_hidden, z, act=SimNorm(cfg.simnorm_dim))
        self.dynamics = mlp(z + t + a, [h, h], z, act=SimNorm(cfg.simnorm_dim))
        self.reward = mlp(z + t + a, [h, h], cfg.num_bins)
        self.termination = mlp(z + t, [h, h], 1) if episodic else None
        self.pi_net = mlp(z + t, [h, h], 2 * a)
        self.Qs = Ensemble(cfg.num_q, z + t + a, [h, h], cfg.num_bins, dropout=cfg.dropout)
        self.apply(weight_init)
        # Zero the last layers of reward and Q: initial predictions are exactly 0 (spec §2.1). pi is not zeroed.
        nn.init.zeros_(_layer(self.reward, -1, nn.Linear).weight)
        nn.init.zeros_(_layer(self.Qs.layers, -1, EnsembleLinear).weight)
        self.target_Qs = copy.deepcopy(self.Qs).requires_grad_(False)
        self.q_dropout_always = cfg.q_dropout == "paper"
        self.train(self.training)
        self.register_buffer("bins", tmath.bin_values(cfg.num_bins, cfg.vmin, cfg.vmax), persistent=False)

    # -- bookkeeping -----------------------------------------------------------------------------------------
    def train(self, mode: bool = True) -> WorldModel:
        super().train(mode)
        # Where the Q ensembles draw dropout masks (cfg.q_dropout, spec §2.1 "Dropout status"): "paper", in every
        # evaluation (TD targets and planning too, as in the paper-era code); "reference", the online Qs in train
        # mode only (the value and policy losses) and the target Qs never.
        self.Qs.train(mode or self.q_dropout_always)
        self.target_Qs.train(self.q_dropout_always)
        return self

    def param_groups(self, lr: float, enc_lr_scale: float) -> list[dict[str, Any]]:
        """Optimizer parameter groups of the world model (the policy prior has its own optimizer)."""
        groups: list[dict[str, Any]] = [
            {"params": list(self.encoder.parameters()), "lr": lr * enc_lr_scale},
            {"params": list(self.dynamics.parameters())},
            {"params": list(self.reward.parameters())},
            {"params": list(self.Qs.parameters())},
        ]
        if self.termination is not None:
            groups.append({"params": list(self.termination.parameters())})
        if self.multitask:
            groups.append({"params": list(self.task_emb.parameters())})
        return groups

    def component_sizes(self) -> dict[str, int]:
        """Learnable parameters of each component (as in the paper's counts: target Qs excluded)."""
        sizes = {
            "encoder": count_parameters(self.encoder),
            "dynamics": count_parameters(self.dynamics),
            "reward": count_parameters(self.reward),
        }
        if self.termination is not None:
            sizes["termination"] = count_parameters(self.termination)
        sizes["policy"] = count_parameters(self.pi_net)
        sizes["Q"] = count_parameters(self.Qs)
        if self.multitask:
            sizes["task"] = count_parameters(self.task_emb)
        sizes["total"] = sum(sizes.values())
        return sizes

    def set_fused_kernels(self, enabled: bool) -> None:
        """Compute every LayerNorm + Mish (all hidden layers) and LayerNorm + SimNorm (encoder and dynamics outputs),
        and the pixel encoder's random shift, with the fused CPU kernels (tdmpc2.kernels)."""
        if enabled and not kernels.available():
            raise RuntimeError("the fused C++ kernels could not be built (see the warning above)")
        for m in self.modules():
            if isinstance(m, NormedLinear | EnsembleLinear | ShiftAug):
                m.fused = enabled

    @torch.no_grad()
    def soft_update_target(self, tau: float) -> None:
        """target <- target + tau * (online - target), every update (spec §2.5 step 8)."""
        torch._foreach_lerp_(list(self.target_Qs.parameters()), list(self.Qs.parameters()), tau)

    # -- task conditioning -----------------------------------------------------------------------------------
    def _with_task(self, x: torch.Tensor, task: torch.Tensor | None) -> torch.Tensor:
        """Append the task embedding: x (..., D) -> (..., D + task_dim)."""
        if not self.multitask:
            return x
        if task is None:
            raise ValueError("a multitask world model needs task ids")
        # task must broadcast against x's leading dims: (B,) for (T, B, D) inputs, (N, 1) for (N, S, D).
        emb = self.task_emb(task.long()).expand(*x.shape[:-1], -1)
        return torch.cat([x, emb.to(x.dtype)], dim=-1)

    def _mask(self, task: torch.Tensor | None) -> torch.Tensor | None:
        if not self.multitask:
            return None
        if task is None:
            raise ValueError("a multitask world model needs task ids")
        return self.action_masks[task.long()]

    # -- components ------------------------------------------------------------------------------------------
    def encode(self, obs: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        """obs (..., *obs_shape) -> z (..., latent_dim)."""
        if self.cfg.obs == "rgb":
            lead = obs.shape[: obs.dim() - 3]
            z: torch.Tensor = self.encoder(obs.reshape(-1, *obs.shape[-3:]))
            return z.view(*lead, -1)
        z = self.encoder(self._with_task(obs, task))
        return z

    def next(self, z: torch.Tensor, a: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        """Latent dynamics: z (..., L), a (..., A) -> z' (..., L)."""
        z_next: torch.Tensor = self.dynamics(torch.cat([self._with_task(z, task), a], dim=-1))
        return z_next

    def reward_logits(self, z: torch.Tensor, a: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        """(..., L), (..., A) -> (..., num_bins) reward logits."""
        logits: torch.Tensor = self.reward(torch.cat([self._with_task(z, task), a], dim=-1))
        return logits

    def termination_logits(self, z: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        """(..., L) -> (..., 1) termination logits (episodic tasks only)."""
        if self.termination is None:
            raise RuntimeError("the termination head exists only with episodic=true")
        logits: torch.Tensor = self.termination(self._with_task(z, task))
        return logits

    def pi(self, z: torch.Tensor, task: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Sample from the squashed-Gaussian policy prior (spec §2.3).

        Returns:
            action (..., A) in (-1, 1) and a dict with ``mean`` (tanh'd), ``log_std``, ``entropy`` (..., 1) and
            ``scaled_entropy`` (..., 1), the term of the policy loss: by default (``entropy=paper``) the
            paper-era formula, -(A_active * (Gaussian log-prob per dim) - tanh correction); ``reference``: the current
            reference code's -A_active * pre-squash log-prob; ``squashed``: the squashed policy's entropy estimate
            -log pi(a|z).
        """
        out: torch.Tensor = self.pi_net(self._with_task(z, task))
        mean, raw = out.chunk(2, dim=-1)
        mean, raw = mean.float(), raw.float()
        log_std = tmath.log_std_from_raw(raw, self.cfg.log_std_min, self.cfg.log_std_max)
        eps = torch.randn_like(mean)
        mask = self._mask(task)
        action_dims: torch.Tensor | float  # (..., 1) per row with task masks, else A
        if mask is not None:
            mean, log_std, eps = mean * mask, log_std * mask, eps * mask
            action_dims = mask.sum(-1, keepdim=True)
        else:
            action_dims = float(self.action_dim)
        log_prob = tmath.gaussian_logprob(eps, log_std)
        scaled_log_prob = log_prob * action_dims
        pre_squash = log_prob
        action = mean + eps * log_std.exp()
        mean, action, log_prob = tmath.squash(mean, action, log_prob)
        mode = self.cfg.entropy  # a config choice, fixed at trace time (no branching on tensor values)
        if mode == "reference":
            # The current reference code's term (spec §2.3, §8.3): -A * (pre-squash log-prob);
            # the tanh correction cancels out of scaled_entropy up to the factor L / (L + 1e-8).
            scaled_entropy = -log_prob * (scaled_log_prob / (log_prob + 1e-8))
        elif mode == "squashed":
            # The entropy of the tanh-squashed Gaussian itself (SAC): -log pi(a|z) with the Jacobian, over the
            # task's own action dims (masked dims add -0.5 ln(2 pi) each to the Gaussian term: taken out again).
            scaled_entropy = -(log_prob + tmath.LOG_SQRT_2PI * (self.action_dim - action_dims))
        else:  # "paper": the paper-era code (spec §2.3): A * (sum(-eps^2/2 - log_std) - 0.5 ln 2pi) - tanh term
            gauss = pre_squash + tmath.LOG_SQRT_2PI * self.action_dim  # sum(-eps^2/2 - log_std)
            scaled_entropy = -(action_dims * (gauss - tmath.LOG_SQRT_2PI) - (pre_squash - log_prob))
        info = {
            "mean": mean,
            "log_std": log_std,
            "entropy": -log_prob,
            "scaled_entropy": scaled_entropy,
        }
        return action, info

    def q_logits(
        self, z: torch.Tensor, a: torch.Tensor, task: torch.Tensor | None = None, target: bool = False,
        detach: bool = False, members: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Q logits of all (or the selected) ensemble members: (..., L), (..., A) -> (M, ..., num_bins)."""
        x = torch.cat([self._with_task(z, task), a], dim=-1)
        net = self.target_Qs if target else self.Qs
        logits: torch.Tensor = net(x, detach=detach, members=members)
        return logits

    def q_value(
        self, z: torch.Tensor, a: torch.Tensor, task: torch.Tensor | None = None,
        reduce: Literal["min", "avg"] = "min", target: bool = False, detach: bool = False,
    ) -> torch.Tensor:
        """Q value from two randomly drawn ensemble members (one pair per call, spec §2.4): (..., 1)."""
        # Only the two drawn members are evaluated (identical values, 2/num_q of the cost). With num_q=2 (the 1M
        # model) the pair is always both members and min/mean do not depend on their order: no draw, no selection.
        idx = torch.rand(self.cfg.num_q, device=z.device).argsort()[:2] if self.cfg.num_q > 2 else None
        q = tmath.two_hot_inv(self.q_logits(z, a, task, target=target, detach=detach, members=idx), self.bins)
        return q.min(0).values if reduce == "min" else q.mean(0)

    def reward_value(self, z: torch.Tensor, a: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        """Decoded reward prediction (..., 1)."""
        return tmath.two_hot_inv(self.reward_logits(z, a, task), self.bins)

    def paired_weights(self) -> dict[str, torch.Tensor] | None:
        """The dynamics and reward MLPs' first two layers stacked as a two-member ensemble (see
        :meth:`next_and_reward`), or None where that path is off (no fused kernels, dropout in those layers). Built
        once per planning call: the copies cost one pass over those weights, not one per horizon step."""
        d1, r1 = _layer(self.dynamics, 0, NormedLinear), _layer(self.reward, 0, NormedLinear)
        if not (use_fused_kernel(d1.weight, d1.fused) and d1.dropout is None and r1.dropout is None):
            return None
        d2, r2 = _layer(self.dynamics, 1, NormedLinear), _layer(self.reward, 1, NormedLinear)

        def pair(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return torch.stack([a, b])

        return {
            "w1": torch.cat([d1.weight, r1.weight]),  # (2h, in): one matmul for both first layers
            "xb1": pair(d1.bias, r1.bias),
            "g1": pair(d1.ln.weight, r1.ln.weight),
            "b1": pair(d1.ln.bias, r1.ln.bias),
            "w2": pair(d2.weight, r2.weight).transpose(1, 2),  # (2, h, h) for one bmm
            "xb2": pair(d2.bias, r2.bias),
            "g2": pair(d2.ln.weight, r2.ln.weight),
            "b2": pair(d2.ln.bias, r2.ln.bias),
        }

    def next_and_reward(
        self, z: torch.Tensor, a: torch.Tensor, task: torch.Tensor | None = None,
        paired: dict[str, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(next(z, a), reward_value(z, a))``: z (..., L), a (..., A) -> (..., L), (..., 1).

        With ``paired`` (from :meth:`paired_weights`) the two MLPs, which read the same input in planning, run as a
        two-member ensemble through the fused kernels: one matmul of twice the width for their first layers and
        one batched matmul for their second (BENCHMARKS.md). Same function, other rounding."""
        x = torch.cat([self._with_task(z, task), a], dim=-1)
        if paired is None:
            z_next: torch.Tensor = self.dynamics(x)
            return z_next, tmath.two_hot_inv(self.reward(x), self.bins)
        lead, h = x.shape[:-1], _layer(self.dynamics, 0, NormedLinear).out_features
        y = F.linear(x.reshape(-1, x.shape[-1]), paired["w1"])  # (N, 2h)
        y = y.view(-1, 2, h).transpose(0, 1)  # (2, N, h): the kernel reads the rows in place
        y = kernels.ln_mish(y, paired["g1"], paired["b1"], x_bias=paired["xb1"])
        y = kernels.ln_mish(torch.bmm(y, paired["w2"]), paired["g2"], paired["b2"], x_bias=paired["xb2"])
        z_next = self.dynamics[2](y[0])
        reward = tmath.two_hot_inv(self.reward[2](y[1]), self.bins)
        return z_next.view(*lead, -1), reward.view(*lead, 1)
