"""The TD-MPC2 agent: acting (MPPI or the policy prior) and one gradient update (paper §3; spec §2.5-2.8)."""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F

from . import kernels
from . import math as tmath
from .config import Config, discount_for
from .envs.spec import EnvSpec
from .logger import note_once
from .planner import MPPI
from .scale import RunningScale
from .world_model import WorldModel

if TYPE_CHECKING:
    from .distributed import Dist

#: The update metrics whose finiteness is tracked (see TDMPC2.nonfinite_updates).
NONFINITE_KEYS = ("total_loss", "grad_norm", "pi_loss", "pi_grad_norm")


@dataclass
class Batch:
    """A batch of sub-trajectories, time-major.

    obs: (H+1, B, *obs_shape); action: (H, B, A); reward: (H, B, 1); terminated: (H, B, 1) in {0, 1};
    task: (B,) task ids or None.
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    task: torch.Tensor | None = None

    def to(self, device: torch.device) -> Batch:
        def move(x: torch.Tensor) -> torch.Tensor:
            return x.to(device, non_blocking=True)

        task = None if self.task is None else move(self.task)
        return Batch(move(self.obs), move(self.action), move(self.reward), move(self.terminated), task)


def resolve_device(name: str) -> torch.device:
    """'auto' -> CUDA when available, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device={name} was requested but CUDA is not available; use device=auto or device=cpu")
    return dev


def cpu_has_bf16() -> bool:
    """True where the CPU has bf16 matmul instructions (AVX512-BF16 or AMX); elsewhere bf16 is emulated and
    slower than float32."""
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:
        return False


def resolve_fast_path(cfg: Config, device: torch.device | None = None) -> Config:
    """Replace compile=auto (None) and dtype=auto by the measured fastest setting for the device.

    CPU: compile=true (with bf16 2.2-2.4x float32 eager on plan+update at model sizes 1, 5 and 19 on an AVX-512/AMX
    CPU, 1.6x in float32 on an AVX2 one, BENCHMARKS.md; the same
    learning as float32 eager on cartpole-balance and cartpole-swingup, 3 seeds each), with bfloat16 autocast where
    the CPU has bf16 instructions. GPU and other devices: float32 eager, the reference's numerics, until the GPU
    paths are measured. fused_kernels=auto: our C++ LayerNorm kernels wherever compile is on on a CPU and they build
    with a vector path, AVX-512 or AVX2 (about 2x on top of compile + bf16 with AVX-512, BENCHMARKS.md; their
    portable scalar loops are slower than inductor's code). Explicit values win.
    """
    device = device or resolve_device(cfg.device)
    on_cpu = device.type == "cpu"
    compile_ = on_cpu if cfg.compile is None else cfg.compile
    dtype = cfg.dtype
    if dtype == "auto":
        dtype = "bfloat16" if on_cpu and compile_ and cpu_has_bf16() else "float32"
    fused = cfg.fused_kernels
    if fused is None:
        fused = on_cpu and compile_ and kernels.vectorized()
    elif fused and not on_cpu:
        raise ValueError("fused_kernels=true is a CPU kernel; on this device use fused_kernels=auto or false")
    elif fused and not kernels.available():
        raise RuntimeError("fused_kernels=true, but the C++ kernels could not be built (see the warning above)")
    return cfg.replace(compile=compile_, dtype=dtype, fused_kernels=fused)


def is_episodic(cfg: Config, spec: EnvSpec) -> bool:
    """episodic=None means: on where the task can terminate (the reference defaults to false everywhere)."""
    return spec.can_terminate if cfg.episodic is None else bool(cfg.episodic)


class _EmbeddingRenormNote(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "embedding_renorm" not in record.getMessage()


class TDMPC2:
    """TD-MPC2 agent.

    Args:
        cfg: configuration (model size already applied by ``parse_overrides``).
        spec: environment facts from ``make_env``.
        device: torch device; default from ``cfg.device``.
    """

    def __init__(self, cfg: Config, spec: EnvSpec, device: torch.device | None = None) -> None:
        self.device = device or resolve_device(cfg.device)
        cfg = resolve_fast_path(cfg, self.device)
        self.cfg, self.spec = cfg, spec
        self.episodic = is_episodic(cfg, spec)
        self.model = WorldModel(
            cfg, spec.obs_shape, spec.action_dim,
            action_dims=list(spec.action_dims) if spec.multitask else None, episodic=self.episodic,
        ).to(self.device)
        self.model.set_fused_kernels(bool(cfg.fused_kernels))  # resolved to a bool above
        self.model.eval()
        # Fused Adam (one kernel over all parameters) on CPU and CUDA; the optimizer steps run eager in every mode.
        self.optim = torch.optim.Adam(self.model.param_groups(cfg.lr, cfg.enc_lr_scale), lr=cfg.lr, fused=True)
        self.pi_optim = torch.optim.Adam(self.model.pi_net.parameters(), lr=cfg.lr, eps=1e-5, fused=True)
        self.scale = RunningScale(cfg.tau).to(self.device)
        self.planner = MPPI(cfg, spec.action_dim)
        if spec.multitask:
            self.discount: torch.Tensor | float = torch.tensor(
                [discount_for(cfg, L) for L in spec.episode_lengths], device=self.device
            )
        else:
            self.discount = discount_for(cfg, spec.episode_length)
        H = cfg.horizon
        self._rho = cfg.rho ** torch.arange(H + 1, device=self.device, dtype=torch.float32)  # (H+1,)
        self._prev_mean = torch.zeros(H, 1, spec.action_dim, device=self.device)
        # Which of NONFINITE_KEYS has been NaN/inf in an update since the last nonfinite_updates(): accumulated on
        # the device, so update() has no host sync; the trainer reads it once per episode and before checkpoints.
        self._nonfinite = torch.zeros(len(NONFINITE_KEYS), dtype=torch.bool, device=self.device)
        # Sums of the planner's diagnostics (first-step std, the prior's share of the elites; means over envs) over
        # the training planning calls since the last plan_stats(): on the device, read once per train.csv row.
        self._plan_stats_sum = torch.zeros(2, device=self.device)
        self._plan_calls = 0
        self._autocast = (
            torch.autocast(self.device.type, dtype=torch.bfloat16) if cfg.dtype == "bfloat16"
            else contextlib.nullcontext()
        )
        # The compiled regions are the loss computations (forward, and through AOTAutograd the backward); the
        # optimizer steps, gradient clipping and the EMA stay eager: they are single fused/foreach kernels already,
        # and Tensor.backward() / Optimizer.step() inside a compiled function only cause graph breaks.
        self._model_loss_fn = self._model_loss
        self._pi_loss_fn = self._pi_loss
        self._pi_q_fn = self._pi_q  # the data-parallel update's compiled part of the policy loss
        self._plan_fn = self.planner.plan
        # Data-parallel training (tdmpc2.distributed; set by enable_distributed): None in a single process, whose
        # update is then exactly the code below without the collectives.
        self._dist: Dist | None = None
        self._cudagraphs = cfg.compile and self.device.type == "cuda"
        self._compile_pending = bool(cfg.compile)  # the first compiled call is announced (it takes minutes)
        if cfg.compile:
            if self.device.type == "cuda":
                # CUDA graphs remove the launch overhead of the many small kernels.
                opts: dict[str, Any] = dict(mode="reduce-overhead")
            else:
                # On the CPU the Python wrapper that launches the fused kernels costs about a third of a planning
                # call (hundreds of small kernels); inductor's C++ wrapper removes it: model_size=1 planning
                # 77 -> 51 ms (on an AVX-512/AMX CPU), at the price of a longer first compile (cached across runs).
                opts = dict(options={"cpp_wrapper": True})
            # dynamic=False: one static graph per shape. Planning sees two batch sizes (N training envs, 1 for
            # evaluation); static kernels for each beat one dynamic-shape graph.
            self._plan_fn = torch.compile(self.planner.plan, dynamic=False, **opts)
            if self.device.type == "cpu":
                # The losses draw the Q-ensemble dropout masks with ATen's random kernels instead of inductor's
                # generated per-element RNG: model_size=1 update 57 -> 48 ms on a 2-core AVX-512/AMX CPU,
                # and the compiled update then consumes the same random stream as the eager one.
                opts = dict(options={**opts["options"], "fallback_random": True})
            if spec.multitask and self.device.type == "cpu":
                # The task embedding's max-norm renormalisation (an in-place op, as in the reference) has no C++
                # shim and goes through inductor's proxy executor: correct, but it warned once per graph.
                ir_log = logging.getLogger("torch._inductor.ir")
                if not any(isinstance(f, _EmbeddingRenormNote) for f in ir_log.filters):
                    ir_log.addFilter(_EmbeddingRenormNote())
            self._model_loss_fn = torch.compile(self._model_loss, dynamic=False, **opts)
            self._pi_loss_fn = torch.compile(self._pi_loss, dynamic=False, **opts)
            self._pi_q_fn = torch.compile(self._pi_q, dynamic=False, **opts)

    def _note_compile(self) -> None:
        """Say once per process, before the first compiled call, why the program is silent for a while."""
        self._compile_pending = False
        note_once("compile", "compiling the planner and update, about 1-3 minutes the first time, cached afterwards "
                             "(compile=false skips it)")

    def warm_up(self, n_envs: int, update: bool = True) -> None:
        """Run every compiled graph once on dummy inputs of the run's shapes, so that compilation happens now and
        not at the first planning call or update inside the loop: training planning for ``n_envs`` states,
        evaluation planning for one, and (``update``) both losses forward and backward on a batch of
        ``batch_size``. Compiling takes minutes on a slow or loaded CPU, and a graph being compiled cannot stop at
        a safe point; before the loop a stop loses nothing (:meth:`tdmpc2.stop.StopRequest.nothing_to_save`).

        Leaves no trace: weights, optimizer states, gradients, the running scale, the warm-start means and the
        torch RNG state are as before (a resumed run continues exactly). Does nothing without compile, and on
        CUDA, where CUDA graphs record on the first calls and the RNG restore is untested.
        """
        if not self.cfg.compile or self.device.type != "cpu":
            return
        cfg, spec = self.cfg, self.spec
        rng = torch.get_rng_state()
        prev_mean, plan_stats = self._prev_mean, (self._plan_stats_sum, self._plan_calls)
        obs_dtype = torch.uint8 if len(spec.obs_shape) == 3 else torch.float32
        if cfg.mpc:
            # The calls exactly as the trainer and evaluate() make them (a (N,) bool tensor; a Python bool), so the
            # compiled graphs' guards match theirs.
            task_n = torch.zeros(n_envs, dtype=torch.long) if spec.multitask else None
            self.act(torch.zeros(n_envs, *spec.obs_shape, dtype=obs_dtype), t0=torch.ones(n_envs, dtype=torch.bool),
                     task=task_n)
            task_1 = torch.zeros(1, dtype=torch.long) if spec.multitask else None
            for t0 in (True, False):
                self.act(torch.zeros(1, *spec.obs_shape, dtype=obs_dtype), t0=t0, eval_mode=True, task=task_1)
        if update:
            H, B, A = cfg.horizon, cfg.batch_size, spec.action_dim
            dev = self.device

            def zeros(*shape: int) -> torch.Tensor:
                return torch.zeros(*shape, device=dev)

            task = torch.zeros(B, dtype=torch.long, device=dev) if spec.multitask else None
            obs = torch.zeros(H + 1, B, *spec.obs_shape, dtype=obs_dtype, device=dev)
            self.model.train()
            loss, zs, _ = self._model_loss_fn(obs, zeros(H, B, A), zeros(H, B, 1), zeros(H, B, 1), task)
            loss.backward()
            if self._dist is None:
                pi_loss, _, _ = self._pi_loss_fn(zs.detach(), task, self.scale.value)
            else:  # the graph the data-parallel update compiles instead (no collectives here)
                q, info = self._pi_q_fn(zs.detach(), task)
                pi_loss, _ = self._pi_objective(q, info, self.scale.value)
            pi_loss.backward()
            self.model.eval()
            for p in self.model.parameters():
                p.grad = None
        self._prev_mean = prev_mean
        self._plan_stats_sum, self._plan_calls = plan_stats
        torch.set_rng_state(rng)

    # -- acting ----------------------------------------------------------------------------------------------
    @property
    def plan_mean(self) -> torch.Tensor:
        """(H, N, A) MPPI means of the last planning call, the warm start of the next one."""
        return self._prev_mean

    @plan_mean.setter
    def plan_mean(self, value: torch.Tensor) -> None:
        self._prev_mean = value

    def _task_discount(self, task: torch.Tensor | None, n_dims: int) -> torch.Tensor | float:
        if isinstance(self.discount, torch.Tensor) and task is not None:
            return self.discount[task].view(-1, *([1] * (n_dims - 1)))
        return self.discount

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, t0: torch.Tensor | bool, eval_mode: bool = False, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Select actions for a batch of observations.

        Args:
            obs: (N, *obs_shape) observations (any device). t0: (N,) bool or a bool, first step of the episode.
            eval_mode: no exploration noise (MPPI) / the policy mean (mpc=false).
            task: (N,) task ids (multitask) or None.
        Returns:
            (N, A) actions in [-1, 1] on the CPU.
        """
        obs = obs.to(self.device, non_blocking=True)
        n = obs.shape[0]
        if task is not None:
            task = task.to(self.device)
        t0 = torch.as_tensor(t0, device=self.device).expand(n) if not isinstance(t0, torch.Tensor) \
            else t0.to(self.device)
        with self._autocast:
            z = self.model.encode(obs, task)
            if self.cfg.mpc:
                if self._prev_mean.shape[1] != n:
                    self._prev_mean = torch.zeros(self.cfg.horizon, n, self.spec.action_dim, device=self.device)
                noise_free = eval_mode and not self.cfg.eval_noise
                if self._compile_pending:
                    self._note_compile()
                if self._cudagraphs:
                    torch.compiler.cudagraph_mark_step_begin()
                action, mean, stats = self._plan_fn(
                    self.model, z, self._prev_mean, t0, self._task_discount(task, 3), task, noise_free, eval_mode
                )
                # A copy: CUDA-graph outputs are overwritten by the next replay, and the mean is the next input.
                self._prev_mean = mean.clone() if self._cudagraphs else mean
                if not eval_mode:
                    self._plan_stats_sum = self._plan_stats_sum + stats.float().mean(0)
                    self._plan_calls += 1
            else:
                action, info = self.model.pi(z, task)
                if eval_mode:
                    action = info["mean"]
        return action.float().cpu()

    def plan_stats(self) -> dict[str, float]:
        """Means over the training planning calls since the last call (and over their envs), then reset:
        ``plan_std``, the planner's final std at the first step over the task's action dims (between min_std
        and max_std), and ``plan_prior_share``, the share of the final elites' score held by the policy prior's
        trajectories (see :meth:`MPPI.plan`). Empty without such calls. One host sync."""
        if not self._plan_calls:
            return {}
        std, prior = (self._plan_stats_sum / self._plan_calls).tolist()
        self._plan_stats_sum = torch.zeros(2, device=self.device)
        self._plan_calls = 0
        return {"plan_std": std, "plan_prior_share": prior}

    # -- learning --------------------------------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One world-model and policy update on a batch; returns detached metric tensors (no host sync).

        Steps (spec §2.5): TD targets, world-model losses, clipped Adam step; policy loss on the detached latents,
        its clipped Adam step; EMA of the target Qs. Data-parallel (:meth:`enable_distributed`): both gradients are
        averaged over the ranks before clipping, and the running scale comes from every rank's Q values.
        """
        batch = batch.to(self.device)
        cfg, model = self.cfg, self.model
        if self._compile_pending:
            self._note_compile()
        if self._cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()
        model.train()
        total_loss, zs, metrics = self._model_loss_fn(
            batch.obs, batch.action, batch.reward, batch.terminated, batch.task
        )
        total_loss.backward()
        if self._dist is not None:  # data-parallel: clip and step with the gradients averaged over the ranks
            self._dist.average_gradients(p for g in self.optim.param_groups for p in g["params"])
        metrics["grad_norm"] = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm).detach()
        self.optim.step()
        self.optim.zero_grad(set_to_none=True)

        if self._dist is None:
            pi_loss, new_scale, pi_metrics = self._pi_loss_fn(zs.detach(), batch.task, self.scale.value)
        else:
            pi_loss, new_scale, pi_metrics = self._pi_loss_distributed(zs.detach(), batch.task)
        pi_loss.backward()
        if self._dist is not None:
            self._dist.average_gradients(p for g in self.pi_optim.param_groups for p in g["params"])
        pi_metrics["pi_grad_norm"] = torch.nn.utils.clip_grad_norm_(
            model.pi_net.parameters(), cfg.grad_clip_norm
        ).detach()
        self.pi_optim.step()
        self.pi_optim.zero_grad(set_to_none=True)
        if model.multitask:
            # Deviation from the reference (documented, spec §2.5): its policy loss leaves stale gradients in the
            # task embedding that leak into the next world-model step. We drop them, as the paper-era code did.
            model.task_emb.weight.grad = None
        self.scale.value.copy_(new_scale)
        model.soft_update_target(cfg.tau)
        model.eval()
        metrics.update(pi_metrics)
        metrics["pi_scale"] = self.scale.value[0].detach()
        self._nonfinite |= ~torch.isfinite(torch.stack([metrics[k].float() for k in NONFINITE_KEYS]))
        if self._cudagraphs:
            # CUDA-graph outputs are overwritten by the next replay; the trainer keeps metrics across updates.
            metrics = {k: v.clone() for k, v in metrics.items()}
        return metrics

    def _model_loss(
        self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor, terminated: torch.Tensor,
        task: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """World-model loss (paper Eq. 5). obs (H+1, B, *obs_shape), action/reward/terminated (H, B, .).

        Returns the total loss, the latent rollout zs (H+1, B, L) and detached metrics.
        """
        cfg, model = self.cfg, self.model
        H = cfg.horizon
        K, vmin, vmax = cfg.num_bins, cfg.vmin, cfg.vmax
        rho = self._rho[:H]
        discount = self._task_discount(task, 2)

        # TD targets: online encoder, sampled policy action, min of two random target Qs (spec §2.5.1).
        with torch.no_grad(), self._autocast:
            next_z = model.encode(obs[1:], task)
            next_a, _ = model.pi(next_z, task)
            # (1 - terminated) at every horizon step (upstream issue #62: not only the last one).
            td_targets = reward + discount * (1 - terminated) * model.q_value(
                next_z, next_a, task, reduce="min", target=True
            ).float()

        with self._autocast:
            z = model.encode(obs[0], task)
            zs = [z]
            consistency = torch.zeros((), device=obs.device)
            for t in range(H):
                z = model.next(z, action[t], task)
                consistency = consistency + rho[t] * F.mse_loss(z.float(), next_z[t].float())
                zs.append(z)
            zs_t = torch.stack(zs)  # (H+1, B, L)
            _zs = zs_t[:-1]
            qs = model.q_logits(_zs, action, task)  # (Q, H, B, K)
            reward_logits = model.reward_logits(_zs, action, task)  # (H, B, K)
            term_logits = model.termination_logits(zs_t[1:], task) if self.episodic else None

        # Losses weighted by rho^t and divided by H (not by sum rho^t), spec §8.5.
        reward_loss = (tmath.soft_ce(reward_logits, reward, K, vmin, vmax).mean(dim=(1, 2)) * rho).sum() / H
        value_ce = tmath.soft_ce(qs, td_targets.unsqueeze(0).expand(qs.shape[0], -1, -1, -1), K, vmin, vmax)
        value_loss = (value_ce.mean(dim=(2, 3)) * rho).sum() / (H * qs.shape[0])
        consistency_loss = consistency / H
        if term_logits is not None:
            termination_loss = F.binary_cross_entropy_with_logits(term_logits.float(), terminated)
        else:
            termination_loss = torch.zeros((), device=obs.device)
        total_loss = (
            cfg.consistency_coef * consistency_loss
            + cfg.reward_coef * reward_loss
            + cfg.termination_coef * termination_loss
            + cfg.value_coef * value_loss
        )
        metrics = {
            "consistency_loss": consistency_loss.detach(),
            "reward_loss": reward_loss.detach(),
            "value_loss": value_loss.detach(),
            "termination_loss": termination_loss.detach(),
            "total_loss": total_loss.detach(),
        }
        if term_logits is not None:
            pred = (torch.sigmoid(term_logits[-1].detach().float()) > 0.5).float()
            true = terminated[-1]
            tp = (pred * true).sum()
            metrics["termination_rate"] = pred.mean()
            metrics["termination_f1"] = 2 * tp / (pred.sum() + true.sum() + 1e-8)
        return total_loss, zs_t, metrics

    def _pi_loss(
        self, zs: torch.Tensor, task: torch.Tensor | None, scale: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Policy prior loss (spec §2.5.7): maximise scaled Q (avg of two random Qs, weights detached, dropout on)
        plus an entropy bonus, weighted by rho^t and averaged over the H+1 latents.

        zs: (H+1, B, L) detached latents. scale: the running scale's value (1,) before this update. Returns the loss,
        the updated scale value (1,) and detached metrics.
        """
        q, info = self._pi_q(zs, task)
        # As in the reference the running scale is first updated with this batch's Q at t=0, then divides; the new
        # value is returned and stored by the caller, so compiled code mutates no state.
        new_scale = self.scale.next_value(q[0].detach(), scale)
        pi_loss, metrics = self._pi_objective(q, info, new_scale)
        return pi_loss, new_scale, metrics

    def _pi_q(
        self, zs: torch.Tensor, task: torch.Tensor | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The policy's actions at zs (H+1, B, L) and their Q (H+1, B, 1), float32 (avg of two random Qs, weights
        detached); returns Q and the policy's info (entropies, log_std) with its sampled ``action``."""
        with self._autocast:
            action, info = self.model.pi(zs, task)
            q = self.model.q_value(zs, action, task, reduce="avg", detach=True).float()
        return q, {**info, "action": action}

    def _pi_objective(
        self, q: torch.Tensor, info: dict[str, torch.Tensor], scale: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The policy loss from Q (H+1, B, 1) divided by the (already updated) scale (1,), and its metrics."""
        q = q / scale
        per_step = -(self.cfg.entropy_coef * info["scaled_entropy"] + q).mean(dim=(1, 2))  # (H+1,)
        pi_loss = (per_step * self._rho).mean()
        # Diagnostics of the prior's spread, over the task's own action dims (a masked dim's action is exactly 0):
        # its mean log_std (bounded by log_std_max) and the share of sampled actions within 1% of the bounds.
        action = info["action"].detach().float()
        active = action.ne(0).float()
        n_active = active.sum().clamp(min=1.0)
        metrics = {
            "pi_loss": pi_loss.detach(),
            "pi_entropy": info["entropy"].mean().detach(),
            "pi_scaled_entropy": info["scaled_entropy"].mean().detach(),
            "pi_log_std": (info["log_std"].detach() * active).sum() / n_active,
            "pi_saturation": ((action.abs() > 0.99).float() * active).sum() / n_active,
        }
        return pi_loss, metrics

    def _pi_loss_distributed(
        self, zs: torch.Tensor, task: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """:meth:`_pi_loss` of a data-parallel update: Q in the (compiled) graph, the running scale from the Q at
        t=0 of every rank's batch (gathered: (N * B, 1)), so it is the same on every rank and equals the scale of
        one process with the whole batch; then the loss, eager (a few elementwise ops)."""
        assert self._dist is not None
        q, info = self._pi_q_fn(zs, task)
        new_scale = self.scale.next_value(self._dist.gather(q[0].detach()), self.scale.value)
        pi_loss, metrics = self._pi_objective(q, info, new_scale)
        return pi_loss, new_scale, metrics

    def enable_distributed(self, dist: Dist) -> None:
        """Train data-parallel from now on: rank 0's weights and scale are copied to every rank, and every update
        averages the gradients over the ranks (see :mod:`tdmpc2.distributed`)."""
        self._dist = dist
        dist.broadcast_agent(self)

    def nonfinite_updates(self) -> list[str]:
        """The losses / gradient norms that were NaN or infinite in an update since the last call (one host sync),
        and clear the flags."""
        flags = self._nonfinite.tolist()
        self._nonfinite.zero_()
        return [k for k, bad in zip(NONFINITE_KEYS, flags, strict=True) if bad]

    # -- state -----------------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optim": self.optim.state_dict(),
            "pi_optim": self.pi_optim.state_dict(),
            "scale": self.scale.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any], strict: bool = True) -> None:
        self.model.load_state_dict(state["model"], strict=strict)
        if "optim" in state:
            self.optim.load_state_dict(state["optim"])
        if "pi_optim" in state:
            self.pi_optim.load_state_dict(state["pi_optim"])
        if "scale" in state:
            self.scale.load_state_dict(state["scale"])
