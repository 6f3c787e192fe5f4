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
        cfg: planning keys (horizon, iterations, num_samples, num_elites, num_pi_trajs, min/max_std, temperature,
            uncertainty_coef, uncertainty_train).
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
        self.uncertainty_coef = float(cfg.uncertainty_coef)
        self.uncertainty_train = bool(cfg.uncertainty_train)
        if self.uncertainty_coef > 0 and cfg.num_q < 2:
            raise ValueError("uncertainty_coef > 0 needs the spread of at least 2 Q-functions (num_q >= 2)")

    @staticmethod
    def uncertainty(
        model: WorldModel, z: torch.Tensor, a: torch.Tensor, task: torch.Tensor | None, coef: float
    ) -> torch.Tensor:
        """Test-time uncertainty penalty of the paper's appendix (Eq. appendix-uncertainty), (..., 1):

            u = c * |avg([q_1, ..., q_N])| * std([q_1, ..., q_N])

        over all N = num_q Q-functions at (z, a); std is torch's default (unbiased, N - 1). The equation writes
        avg(q); the text scales "by the (magnitude of) mean value predictions", so we take |avg| (the same for
        non-negative values; with avg < 0 the plain product would reward disagreement instead of penalizing it).
        """
        q = tmath.two_hot_inv(model.q_logits(z, a, task), model.bins)  # (M, ..., 1) float32
        return coef * q.mean(0).abs() * q.std(0)

    def estimate_value(
        self, model: WorldModel, z: torch.Tensor, actions: torch.Tensor, task: torch.Tensor | None,
        discount: torch.Tensor | float, paired: dict[str, torch.Tensor] | None = None,
        uncertainty_coef: float = 0.0,
    ) -> torch.Tensor:
        """Discounted H-step model return plus the terminal Q value (paper Eq. 8), minus the uncertainty
        penalties of Eq. appendix-mppi-uncertainty when ``uncertainty_coef`` > 0.

        Args:
            z: (N, S, L) start latents (one per sample). actions: (H, N, S, A). task: (N, 1) or None.
            discount: float, or (N, 1, 1) per-task discounts.
            paired: ``model.paired_weights()`` (fused CPU kernels), built once per planning call.
            uncertainty_coef: c of :meth:`uncertainty`, a Python float: 0 (the default) traces exactly the
                unpenalized computation.
        Returns:
            (N, S, 1) values.
        """
        G = torch.zeros(*z.shape[:-1], 1, device=z.device)
        disc: torch.Tensor | float = 1.0
        alive = torch.ones_like(G)
        # Eq. appendix-mppi-uncertainty: gamma^H Q(z_H, a_H) - u_H + sum_{h=0}^{H-1} (gamma^h R(z_h, a_h) - u_h).
        # Our reading: u_h is subtracted at every step h = 0..H-1 (at the sampled (z_h, a_h), before the step) and
        # at the terminal (z_H, pi(z_H)), *undiscounted* (the equation discounts R and Q but not u). Like the
        # rewards, a step's penalty is dropped once the rollout is predicted to have terminated (episodic tasks).
        penalize = uncertainty_coef > 0  # Python float: decided at trace time, never on tensor values
        for t in range(self.horizon):
            if penalize:
                G = G - alive * self.uncertainty(model, z, actions[t], task, uncertainty_coef)
            z, r = model.next_and_reward(z, actions[t], task, paired)
            G = G + disc * alive * r
            disc = disc * discount
            if model.episodic:
                # Once a rollout is predicted to terminate, later rewards and the bootstrap are dropped.
                done = (torch.sigmoid(model.termination_logits(z, task).float()) > 0.5).float()
                alive = alive * (1 - done)
        a, _ = model.pi(z, task)
        if penalize:
            G = G - alive * self.uncertainty(model, z, a, task, uncertainty_coef)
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
        evaluating: bool | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Plan one action per state.

        Args:
            z: (N, L) latent states. prev_mean: (H, N, A) previous plan means (warm start).
            t0: (N,) bool, true at the first step of an episode (no warm start).
            discount: float or (N, 1, 1). task: (N,) task ids or None.
            eval_mode: no exploration noise on the executed action.
            evaluating: planning for evaluation (the uncertainty penalty applies; in training only with
                ``uncertainty_train``); None: the same as ``eval_mode`` (the agent passes it apart, since evaluation
                with ``eval_noise=true`` plans with noise).
        Returns:
            action (N, A) in [-1, 1], the new mean (H, N, A) to pass back as ``prev_mean`` next step, and
            diagnostics (N, 2) (logged, never used): the final std of the first step averaged over the task's
            action dims (the scale of the exploration noise in training), and the share of the final elites'
            score held by the policy prior's trajectories (the chance that the executed action is one of theirs).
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
        evaluating = eval_mode if evaluating is None else evaluating
        coef = self.uncertainty_coef if (evaluating or self.uncertainty_train) else 0.0
        for _ in range(self.iterations):
            noise = torch.randn(H, N, S - P, A, device=z.device)
            actions = (mean.unsqueeze(2) + std.unsqueeze(2) * noise).clamp(-1, 1)
            if pi_actions is not None:
                actions = torch.cat([pi_actions.to(actions.dtype), actions], dim=2)  # (H, N, S, A)
            if mask is not None:
                actions = actions * mask
            value = self.estimate_value(model, zs, actions, task_b, discount, paired, coef)
            value = value.nan_to_num(0.0).squeeze(-1)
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
        active = std[0].ne(0)  # masked action dims have std 0; the others at least min_std
        spread = (std[0] * active).sum(-1) / active.sum(-1).clamp(min=1)  # (N,)
        from_prior = (score * (elite_idx < P)).sum(1)  # (N,); elites 0..P-1 of the samples are the prior's
        return first.clamp(-1, 1), mean, torch.stack([spread, from_prior], dim=-1)
