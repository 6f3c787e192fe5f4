"""MPPI planning in latent space, guided by the policy prior (paper §3.2, Algorithm 1; spec §2.8).

The planner is batched over N independent states (one per environment) and holds no state of its own: the
warm-start mean is passed in and returned explicitly.
"""

from __future__ import annotations

import torch

from . import math as tmath
from .config import Config, planning_iterations
from .world_model import WorldModel


class MPPI:
    """Model predictive path integral control with ``num_pi_trajs`` policy-prior proposals.

    Args:
        cfg: planning keys (horizon, iterations, num_samples, num_elites, num_pi_trajs, min/max_std, temperature).
        action_dim: A; with A >= 20 two extra iterations are run.
    """

    def __init__(self, cfg: Config, action_dim: int) -> None:
        self.horizon = cfg.horizon
        self.iterations = planning_iterations(cfg, action_dim)
        self.num_samples = cfg.num_samples
        self.num_elites = cfg.num_elites
        self.num_pi_trajs = cfg.num_pi_trajs
        self.min_std, self.max_std = cfg.min_std, cfg.max_std
        self.temperature = cfg.temperature
        self.action_dim = action_dim

    def estimate_value(
        self, model: WorldModel, z: torch.Tensor, actions: torch.Tensor, task: torch.Tensor | None,
        discount: torch.Tensor | float, paired: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Discounted H-step model return plus the terminal Q value (paper Eq. 8).

        Args:
            z: (N, S, L) start latents (one per sample). actions: (H, N, S, A). task: (N, 1) or None.
            discount: float, or (N, 1, 1) per-task discounts.
            paired: ``model.paired_weights()`` (fused CPU kernels), built once per planning call.
        Returns:
            (N, S, 1) values.
        """
        G = torch.zeros(*z.shape[:-1], 1, device=z.device)
        disc: torch.Tensor | float = 1.0
        alive = torch.ones_like(G)
        for t in range(self.horizon):
            z, r = model.next_and_reward(z, actions[t], task, paired)
            G = G + disc * alive * r
            disc = disc * discount
            if model.episodic:
                # Once a rollout is predicted to terminate, later rewards and the bootstrap are dropped.
                done = (torch.sigmoid(model.termination_logits(z, task).float()) > 0.5).float()
                alive = alive * (1 - done)
        a, _ = model.pi(z, task)
        return G + disc * alive * model.q_value(z, a, task, reduce="avg")

    @torch.no_grad()
    def plan(
        self,
        model: WorldModel,
        z: torch.Tensor,
        prev_mean: torch.Tensor,
        t0: torch.Tensor,
        discount: torch.Tensor | float,
        task: torch.Tensor | None = None,
        eval_mode: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Plan one action per state.

        Args:
            z: (N, L) latent states. prev_mean: (H, N, A) previous plan means (warm start).
            t0: (N,) bool, true at the first step of an episode (no warm start).
            discount: float or (N, 1, 1). task: (N,) task ids or None.
            eval_mode: no exploration noise on the executed action.
        Returns:
            action (N, A) in [-1, 1] and the new mean (H, N, A) to pass back as ``prev_mean`` next step.
        """
        H, S, E, P, A = self.horizon, self.num_samples, self.num_elites, self.num_pi_trajs, self.action_dim
        N = z.shape[0]
        task_b = task.view(N, 1) if task is not None else None
        mask = model.action_masks[task].unsqueeze(1) if task is not None else None  # (N, 1, A)
        zs = z.unsqueeze(1).expand(N, S, z.shape[-1])
        pi_actions = None
        if P > 0:
            # Policy-prior trajectories are rolled out once and reused in every iteration (spec §8.9).
            _z = z.unsqueeze(1).expand(N, P, z.shape[-1])
            steps = []
            for t in range(H):
                a_t, _ = model.pi(_z, task_b)
                steps.append(a_t)
                if t < H - 1:
                    _z = model.next(_z, a_t, task_b)
            pi_actions = torch.stack(steps)  # (H, N, P, A)
        # Warm start: previous mean shifted by one step, last step reset to 0; std always restarts at max_std.
        shifted = torch.cat([prev_mean[1:], torch.zeros_like(prev_mean[:1])], dim=0)
        mean = torch.where(t0.view(1, N, 1), torch.zeros_like(shifted), shifted)
        std = torch.full((H, N, A), self.max_std, device=z.device)
        paired = model.paired_weights()
        for _ in range(self.iterations):
            noise = torch.randn(H, N, S - P, A, device=z.device)
            actions = (mean.unsqueeze(2) + std.unsqueeze(2) * noise).clamp(-1, 1)
            if pi_actions is not None:
                actions = torch.cat([pi_actions.to(actions.dtype), actions], dim=2)  # (H, N, S, A)
            if mask is not None:
                actions = actions * mask
            value = self.estimate_value(model, zs, actions, task_b, discount, paired).nan_to_num(0.0).squeeze(-1)
            elite_value, elite_idx = torch.topk(value, E, dim=1)  # (N, E)
            elite_actions = actions.gather(2, elite_idx.view(1, N, E, 1).expand(H, N, E, A))
            score = torch.exp(self.temperature * (elite_value - elite_value.max(1, keepdim=True).values))
            score = score / score.sum(1, keepdim=True)
            w = score.view(1, N, E, 1)
            denom = score.sum(1).view(1, N, 1) + 1e-9
            mean = (w * elite_actions).sum(2) / denom
            std = ((w * (elite_actions - mean.unsqueeze(2)).pow(2)).sum(2) / denom).sqrt()
            std = std.clamp(self.min_std, self.max_std)
            if mask is not None:
                mean, std = mean * mask.transpose(0, 1), std * mask.transpose(0, 1)
        # Execute the first action of one elite drawn in proportion to its score (not the mean).
        choice = tmath.gumbel_argmax(score.log(), dim=1)  # (N,)
        first = elite_actions[0].gather(1, choice.view(N, 1, 1).expand(N, 1, A)).squeeze(1)
        if not eval_mode:
            first = first + std[0] * torch.randn_like(first)
        return first.clamp(-1, 1), mean
