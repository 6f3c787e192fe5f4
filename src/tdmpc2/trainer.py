"""Online single-task training loop (spec §6.1, §2.9) with evaluation, logging, checkpoints and resume."""

from __future__ import annotations

import random
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt_io
from .agent import TDMPC2
from .buffer import ReplayBuffer
from .config import Config, ConfigError, seed_steps_for
from .envs import EnvSpec, make_env
from .logger import Logger

CHECKPOINT_NAME = "checkpoint.pt"


def set_seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)


def to_tensor(obs: np.ndarray) -> torch.Tensor:
    t = torch.from_numpy(np.asarray(obs))
    return t if t.dtype == torch.uint8 else t.float()


@dataclass
class TrainResult:
    """What a finished (or interrupted) run reached."""

    agent: TDMPC2
    step: int  # agent steps taken
    num_updates: int
    episodes: int
    evals: list[dict] = field(default_factory=list)
    run_dir: Path | None = None
    interrupted: bool = False


def evaluate(agent: TDMPC2, env, episodes: int, seed: int | None = None, video: list | None = None) -> dict:
    """Run ``episodes`` evaluation episodes without exploration noise; returns mean reward/success/length.
    If ``video`` is a list, the frames of the first episode are appended to it."""
    rewards, successes, lengths = [], [], []
    for i in range(episodes):
        obs, info = env.reset(seed=None if seed is None else seed + i)
        done, ep_reward, t = False, 0.0, 0
        while not done:
            if video is not None and i == 0:
                video.append(env.unwrapped.render())
            action = agent.act(to_tensor(obs).unsqueeze(0), t0=t == 0, eval_mode=True)[0]
            obs, reward, terminated, truncated, info = env.step(action.numpy())
            ep_reward += float(reward)
            t += 1
            done = terminated or truncated
        rewards.append(ep_reward)
        successes.append(float(info.get("success", 0.0)))
        lengths.append(t)
    return {
        "episode_reward": float(np.mean(rewards)),
        "episode_success": float(np.mean(successes)),
        "episode_length": float(np.mean(lengths)),
    }


class OnlineTrainer:
    """Single-task online RL.

    Faithful to the reference loop: random actions for agent steps 0..seed_steps (inclusive), then ``seed_steps``
    updates at once, then one update per agent step (UTD 1 per agent step); episodes enter the buffer when they
    end; evaluation runs at the first episode boundary at or after every ``eval_freq`` agent steps (step 0
    included). Checkpoints are written at episode boundaries every ``checkpoint_freq`` agent steps and on Ctrl-C.
    """

    def __init__(self, cfg: Config) -> None:
        if cfg.multitask:
            raise ConfigError(f"task={cfg.task} is a multitask set: online training is single-task (multitask "
                              "training from the mt30/mt80 datasets is offline)")
        self.cfg = cfg
        self.run_dir = cfg.run_dir
        self.ckpt_path = self.run_dir / "models" / CHECKPOINT_NAME
        set_seed(cfg.seed)
        self.env, self.spec = make_env(cfg)
        self.env.action_space.seed(cfg.seed)
        # A separate evaluation env, so evaluations do not perturb the training episode stream.
        self.eval_env, _ = make_env(cfg, seed=cfg.seed + 1_000_003)
        self.agent = TDMPC2(cfg, self.spec)
        self.seed_steps = seed_steps_for(cfg, self.spec.episode_length)
        # buffer_size counts transitions (as the reference's rows, capped by steps); each stored episode also
        # has one observation-only row and storage may leave up to one episode unused when it wraps.
        L = self.spec.episode_length
        transitions = min(cfg.buffer_size, cfg.steps + 1)
        capacity = transitions + transitions // L + 2 * (L + 1)
        self.buffer = ReplayBuffer(capacity, cfg.horizon, cfg.batch_size, cfg.buffer_sampling, seed=cfg.seed)
        self.step = 0
        self.episodes = 0
        self.num_updates = 0
        self.elapsed_before = 0.0  # wall time of earlier (resumed) segments
        self.evals: list[dict] = []
        resume_step = None
        if cfg.resume and self.ckpt_path.is_file():
            resume_step = self._restore(self.ckpt_path)
        self.logger = Logger(cfg, self.run_dir, cfg.steps, self.spec.action_repeat, resume_step=resume_step)
        if resume_step is not None:
            self.logger.info(f"resumed from {self.ckpt_path} at agent step {self.step:,} "
                             f"({self.num_updates:,} updates, {self.buffer.num_stored_episodes} stored episodes)")

    # -- checkpoints -----------------------------------------------------------------------------------------
    def _trainer_state(self, step: int) -> dict:
        return {
            "step": step, "episodes": self.episodes, "num_updates": self.num_updates,
            "elapsed": self.elapsed_before + time.time() - self._t0, "evals": self.evals,
        }

    def save(self, step: int) -> None:
        state = ckpt_io.make_checkpoint(
            self.agent, self._trainer_state(step), self.buffer if self.cfg.save_buffer else None
        )
        ckpt_io.atomic_save(state, self.ckpt_path)

    def _restore(self, path: Path) -> int:
        ckpt = ckpt_io.load_file(path)
        ckpt_io.check_compatible(ckpt, self.cfg, self.agent.model)
        self.agent.load_state_dict(ckpt["agent"])
        t = ckpt["trainer"]
        self.step, self.episodes, self.num_updates = t["step"], t["episodes"], t["num_updates"]
        self.elapsed_before, self.evals = t["elapsed"], list(t["evals"])
        if ckpt.get("buffer") is not None:
            self.buffer.load_state_dict(ckpt["buffer"])
        ckpt_io.set_rng_state(ckpt["rng"])
        return self.step

    # -- loop ------------------------------------------------------------------------------------------------
    def _elapsed(self) -> float:
        return self.elapsed_before + time.time() - self._t0

    def _eval(self, step: int) -> None:
        video: list | None = [] if self.cfg.save_video else None
        metrics = evaluate(self.agent, self.eval_env, self.cfg.eval_episodes, video=video)
        row = {"agent_step": step, "episode": self.episodes, **metrics, "elapsed_time": self._elapsed()}
        self.evals.append(row)
        self.logger.log_eval(row)
        if video:
            from .video import save_video

            save_video(video, self.run_dir / "videos" / f"eval_{step}.mp4")

    def _new_episode(self, obs: np.ndarray) -> dict[str, list]:
        a_nan = np.full(self.spec.action_dim, np.nan, dtype=np.float32)
        return {"obs": [to_tensor(obs)], "action": [torch.from_numpy(a_nan)], "reward": [float("nan")],
                "terminated": [0.0]}

    def _finish_episode(self, ep: dict[str, list]) -> dict[str, torch.Tensor]:
        return {
            "obs": torch.stack(ep["obs"]),
            "action": torch.stack(ep["action"]).float(),
            "reward": torch.tensor(ep["reward"], dtype=torch.float32),
            "terminated": torch.tensor(ep["terminated"], dtype=torch.float32),
        }

    def train(self) -> TrainResult:
        cfg, agent = self.cfg, self.agent
        self._t0 = time.time()
        interrupted = False
        prev_handler = signal.getsignal(signal.SIGTERM)
        # SIGTERM (e.g. a job scheduler) is handled like Ctrl-C: save a checkpoint, then stop.
        signal.signal(signal.SIGTERM, _raise_interrupt)
        step = self.step
        episode_start = step
        done, eval_next = True, False
        ep: dict[str, list] = {}
        ep_metrics: list[dict[str, torch.Tensor]] = []
        ep_reward, t, obs = 0.0, 0, None
        ep_t0, ep_updates = time.time(), 0
        info: dict = {}
        terminated, first_reset = False, True
        try:
            while step <= cfg.steps:
                if step % cfg.eval_freq == 0:
                    eval_next = True
                if done:
                    if eval_next:
                        # Skip the evaluation a resumed run already has for this step.
                        if not any(e["agent_step"] == step for e in self.evals):
                            self._eval(step)
                        eval_next = False
                    if step > episode_start and ep:
                        self.buffer.add(self._finish_episode(ep))
                        self.episodes += 1
                        self._log_episode(step, ep_reward, t, info, terminated, ep_metrics,
                                          time.time() - ep_t0, ep_updates)
                        if cfg.save_agent and (step // cfg.steps_per_checkpoint
                                               > episode_start // cfg.steps_per_checkpoint):
                            self.save(step)
                    # Seed the first reset of this (possibly resumed) process; later resets continue its RNG.
                    obs, _ = self.env.reset(seed=cfg.seed + self.episodes if first_reset else None)
                    first_reset = False
                    ep, ep_metrics, ep_reward, t = self._new_episode(obs), [], 0.0, 0
                    episode_start, ep_t0, ep_updates = step, time.time(), 0
                    terminated = False
                if step <= self.seed_steps and self.num_updates == 0:
                    action = torch.from_numpy(self.env.action_space.sample()).float()
                else:
                    action = agent.act(to_tensor(obs).unsqueeze(0), t0=t == 0)[0]
                obs, reward, terminated, truncated, info = self.env.step(action.numpy())
                if terminated and not agent.episodic:
                    raise RuntimeError(
                        f"task {cfg.task} terminated at step {t + 1} of an episode but episodic=false: "
                        "rerun with episodic=true (termination head and termination-aware targets)"
                    )
                ep["obs"].append(to_tensor(obs))
                ep["action"].append(action.float())
                ep["reward"].append(float(reward))
                ep["terminated"].append(float(terminated))
                ep_reward += float(reward)
                t += 1
                done = terminated or truncated
                if step >= self.seed_steps and self.buffer.can_sample():
                    n = self.seed_steps if self.num_updates == 0 else 1
                    for _ in range(n):
                        ep_metrics.append(agent.update(self.buffer.sample()))
                    self.num_updates += n
                    ep_updates += n
                step += 1
                self.logger.progress(step, f"| episodes {self.episodes} | updates {self.num_updates:,}")
        except KeyboardInterrupt:
            interrupted = True
            # The partial episode is dropped; the checkpoint resumes at the start of that episode.
            if cfg.save_agent:
                self.save(episode_start)
            self.logger.info(f"\ninterrupted at agent step {step:,}; checkpoint written at step "
                             f"{episode_start:,}: rerun the same command with resume=true to continue")
        except BaseException:
            self.logger.close()
            raise
        finally:
            signal.signal(signal.SIGTERM, prev_handler)
        # The reference loop takes steps + 1 env steps; the last one starts an episode that is dropped.
        step = min(step, cfg.steps)
        if not interrupted and cfg.save_agent:
            self.save(step)
            ckpt_io.atomic_save(ckpt_io.make_checkpoint(agent, self._trainer_state(step)),
                                self.run_dir / "models" / "final.pt")
        self.logger.close()
        return TrainResult(agent, step, self.num_updates, self.episodes, self.evals,
                           self.run_dir, interrupted)

    def _log_episode(self, step, ep_reward, length, info, terminated, metrics, wall, n_updates) -> None:
        row = {"agent_step": step, "episode": self.episodes, "episode_reward": ep_reward,
               "episode_success": float(info.get("success", 0.0)), "episode_length": length,
               "episode_terminated": float(bool(terminated)), "num_updates": self.num_updates,
               "agent_steps_per_second": length / max(wall, 1e-9),
               "updates_per_second": n_updates / max(wall, 1e-9), "elapsed_time": self._elapsed()}
        if metrics:
            # One host sync per episode, not per update: stack on device, then read back.
            keys = list(metrics[0])
            means = torch.stack([torch.stack([m[k].float() for m in metrics]).mean() for k in keys]).tolist()
            row.update(dict(zip(keys, means, strict=True)))
        self.logger.log_train(row)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def train(cfg: Config) -> TrainResult:
    """Train an agent online on ``cfg.task``; see :class:`OnlineTrainer`."""
    return OnlineTrainer(cfg).train()


__all__ = ["EnvSpec", "OnlineTrainer", "TrainResult", "evaluate", "train"]
