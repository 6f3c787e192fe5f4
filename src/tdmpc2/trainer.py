"""Online single-task training loop (spec §6.1, §2.9) from one or N vectorized environments, with evaluation,
logging, checkpoints and resume."""

from __future__ import annotations

import random
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt_io
from .agent import TDMPC2, resolve_fast_path
from .buffer import ReplayBuffer
from .config import Config, ConfigError, seed_steps_for
from .envs import EnvSpec, make_env
from .envs.vector import make_vector_env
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


def evaluate(
    agent: TDMPC2, env, episodes: int, seed: int | None = None, video: list | None = None, task: int | None = None
) -> dict:
    """Run ``episodes`` evaluation episodes without exploration noise; returns mean reward/success/length.
    If ``video`` is a list, the frames of the first episode are appended to it. ``task``: the task id within a
    multitask set (the env is reset to that task and the agent is conditioned on it)."""
    rewards, successes, lengths = [], [], []
    options = {"task": task} if task is not None else None
    task_t = torch.tensor([task]) if task is not None else None
    for i in range(episodes):
        obs, info = env.reset(seed=None if seed is None else seed + i, options=options)
        done, ep_reward, t = False, 0.0, 0
        while not done:
            if video is not None and i == 0:
                video.append(env.unwrapped.render())
            action = agent.act(to_tensor(obs).unsqueeze(0), t0=t == 0, eval_mode=True, task=task_t)[0]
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


def normalized_score(task: str, result: dict) -> float:
    """The reference's per-task score of a multitask evaluation: success x 100 for Meta-World, reward / 10 for the
    others (DMControl returns are in [0, 1000]); the set's normalized score is the mean over its tasks."""
    return 100.0 * result["episode_success"] if task.startswith("mw-") else result["episode_reward"] / 10.0


def evaluate_tasks(
    agent: TDMPC2, env, episodes: int, tasks: list[int] | None = None, seed: int | None = None,
    on_task=None, batched: bool = True,
) -> dict:
    """Evaluate a multitask agent on the tasks ``tasks`` (ids; default all) of its set, ``episodes`` each.

    ``batched`` (default): the tasks with the same episode length run side by side, one batched planning call
    per step for all of them (an mt80 evaluation is then 2 x 500 + ... planning calls per episode round instead of
    30 x 500 + 50 x 100), episode ``e`` of every task reset with seed ``seed + e`` as in :func:`evaluate`. With
    ``batched=False`` the tasks are evaluated one after another by :func:`evaluate`.

    Returns ``{"tasks": {name: result}, "normalized_score": mean score}``; ``on_task(name, result)`` is called
    as tasks finish (for progress output).
    """
    ids = list(range(len(env.tasks))) if tasks is None else list(tasks)
    results: dict[str, dict] = {}
    if not batched:
        for i in ids:
            results[env.tasks[i]] = evaluate(agent, env, episodes, seed=seed, task=i)
            if on_task is not None:
                on_task(env.tasks[i], results[env.tasks[i]])
    else:
        groups: dict[int, list[int]] = {}
        for i in ids:
            groups.setdefault(env.spec_of(i).episode_length, []).append(i)
        for group in groups.values():
            per_task = _evaluate_side_by_side(agent, env, group, episodes, seed)
            for i in group:
                results[env.tasks[i]] = per_task[i]
                if on_task is not None:
                    on_task(env.tasks[i], per_task[i])
        results = {env.tasks[i]: results[env.tasks[i]] for i in ids}  # in the order asked for
    score = float(np.mean([normalized_score(n, r) for n, r in results.items()]))
    return {"tasks": results, "normalized_score": score}


def _evaluate_side_by_side(agent: TDMPC2, env, ids: list[int], episodes: int, seed: int | None) -> dict[int, dict]:
    """``episodes`` evaluation episodes of each task of ``ids`` (a MultitaskEnv's), all tasks stepped together with
    one planning call for the N = len(ids) states per step. Finished episodes keep their slot (their actions are
    ignored) so the batch shape, and with it any compiled graph, stays the same."""
    n = len(ids)
    subs = [env.env(i) for i in ids]
    task = torch.tensor(ids)
    stats = {i: {"r": [], "s": [], "l": []} for i in ids}
    for e in range(episodes):
        obs = [env.pad(sub.reset(seed=None if seed is None else seed + e)[0]) for sub in subs]
        done = [False] * n
        ret, length, success = [0.0] * n, [0] * n, [0.0] * n
        t = 0
        while not all(done):
            batch = torch.from_numpy(np.stack(obs)).float()
            actions = agent.act(batch, t0=t == 0, eval_mode=True, task=task)
            for j, (i, sub) in enumerate(zip(ids, subs, strict=True)):
                if done[j]:
                    continue
                o, r, terminated, truncated, info = sub.step(actions[j, : env.action_dims[i]].numpy())
                obs[j] = env.pad(o)
                ret[j] += float(r)
                length[j] += 1
                success[j] = float(info.get("success", 0.0))
                done[j] = bool(terminated or truncated)
            t += 1
        for j, i in enumerate(ids):
            stats[i]["r"].append(ret[j])
            stats[i]["s"].append(success[j])
            stats[i]["l"].append(length[j])
    return {i: {"episode_reward": float(np.mean(v["r"])), "episode_success": float(np.mean(v["s"])),
                "episode_length": float(np.mean(v["l"]))} for i, v in stats.items()}


class _EnvSlot:
    """The episode in progress in one training env: the rows it will add to the buffer and what gets logged."""

    def __init__(self, start: int) -> None:
        self.done = True  # no episode in progress: the env is reset before its next step
        self.ep: dict[str, list] = {}  # rows of the episode; emptied once it is in the buffer
        self.reward = 0.0
        self.t = 0  # steps of this env in the episode
        self.start = start  # agent step (summed over envs) at which the episode began
        self.wall = time.time()
        self.updates = 0  # updates since the episode began
        self.info: dict = {}
        self.terminated = False

    def begin(self, ep: dict[str, list], step: int) -> None:
        self.done, self.ep, self.reward, self.t = False, ep, 0.0, 0
        self.start, self.wall, self.updates, self.terminated = step, time.time(), 0, False

    def record(self, obs: torch.Tensor, action: torch.Tensor, reward, terminated, truncated, info: dict) -> None:
        self.ep["obs"].append(obs)
        self.ep["action"].append(action.float())
        self.ep["reward"].append(float(reward))
        self.ep["terminated"].append(float(terminated))
        self.reward += float(reward)
        self.t += 1
        self.info, self.terminated = info, terminated
        self.done = terminated or truncated


class OnlineTrainer:
    """Single-task online RL from ``num_envs`` environments.

    With one env (the default) this is the reference loop: random actions for agent steps 0..seed_steps
    (inclusive), then ``seed_steps`` updates at once, then one update per agent step (UTD 1 per agent step);
    episodes enter the buffer when they end; evaluation runs at the first episode boundary at or after every
    ``eval_freq`` agent steps (step 0 included). Checkpoints are written at episode boundaries every
    ``checkpoint_freq`` agent steps and on Ctrl-C.

    With ``num_envs=N > 1`` (``vector_backend`` sync or async, see :mod:`tdmpc2.envs.vector`), env ``i`` is seeded
    with ``seed + i`` and every vector step plans for all N observations in ONE batched ``agent.act`` call (``t0``
    per env: an env's warm start is dropped exactly at its own episode start). ``steps`` counts agent steps summed
    over the envs, so a vector step advances it by N and covers agent steps ``step .. step + N - 1``:

    * seed phase: random actions in every vector step that starts at or before ``seed_steps``;
    * updates (UTD as in the paper: one update per agent step, whatever N): each agent step of the vector step at
      or after ``seed_steps`` (and at most ``steps``) gets one update, so N per vector step after the seed phase,
      except that the first such agent step of the run gets the ``seed_steps`` pretraining updates instead (once);
      the total is ``steps`` updates, as with one env. Updates wait until the buffer holds a full slice, i.e.
      until the first episode of some env has ended (about N * episode_length agent steps for fixed-length tasks);
    * each env's finished episode enters the buffer on its own, at the start of the next vector step (with its
      own length, ``terminated`` and ``truncated`` kept apart), and gets its own train.csv row (column ``env``);
    * evaluation (single env, ``eval_env``) runs at the first vector step at or after every ``eval_freq`` agent
      steps, without waiting for episode boundaries (the envs share none), and keeps the training envs' warm
      starts; an evaluation due at the last multiple of ``eval_freq`` runs after the loop if no vector step
      started at or after it.

    Checkpoints with N > 1: the envs are never all between episodes, so a checkpoint at agent step ``s`` (a vector
    step start, the first at or after each ``checkpoint_freq``, and on Ctrl-C the start of the interrupted vector
    step) stores every episode finished by ``s`` and drops the episodes in progress; ``step``, updates, evals and
    logs are all those at ``s`` (nothing rewinds, so UTD and logs stay exact across a resume) and the transitions
    of the dropped partial episodes, counted in ``s`` but not stored, are recorded as ``unstored_steps``. A resumed
    run resets every env. (With one env, a Ctrl-C checkpoint instead rewinds to the start of the interrupted
    episode, as before; that is consistent there because nothing is logged mid-episode.)
    """

    def __init__(self, cfg: Config) -> None:
        if cfg.multitask:
            raise ConfigError(f"task={cfg.task} is a multitask set: online training is single-task; train it "
                              "offline from its dataset (tdmpc2.offline.OfflineTrainer, `tdmpc2 train` picks it)")
        # compile/dtype "auto" resolved here, so config.json and the logs record what ran.
        cfg = resolve_fast_path(cfg)
        from .finetune import resolve_finetune

        cfg, pretrained = resolve_finetune(cfg)  # finetune=PATH: a multitask model, finetuned on this task
        self.cfg = cfg
        self.num_envs = cfg.num_envs
        self.run_dir = cfg.run_dir
        self.ckpt_path = self.run_dir / "models" / CHECKPOINT_NAME
        set_seed(cfg.seed)
        # Env i: make_env seed and action-space seed cfg.seed + i (N = 1: exactly the single env of before).
        self.envs = make_vector_env(cfg)
        self.spec = self.envs.spec
        # A separate evaluation env, so evaluations do not perturb the training episode stream.
        self.eval_env, _ = make_env(cfg, seed=cfg.seed + 1_000_003)
        self.agent = TDMPC2(cfg, self.spec)
        # A task-conditioned agent (finetuning a multitask model) sees task id 0 throughout.
        self.task_ids = torch.zeros(self.num_envs, dtype=torch.long) if self.spec.multitask else None
        if pretrained is not None and not (cfg.resume and self.ckpt_path.is_file()):
            from .finetune import load_pretrained

            load_pretrained(self.agent.model, pretrained, cfg)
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
        self._fast_path_changes: list[str] = []  # compile/dtype that differ from a restored checkpoint's run
        if cfg.resume and self.ckpt_path.is_file():
            resume_step = self._restore(self.ckpt_path)
        self.logger = Logger(cfg, self.run_dir, cfg.steps, self.spec.action_repeat, resume_step=resume_step)
        if resume_step is not None:
            self.logger.info(f"resumed from {self.ckpt_path} at agent step {self.step:,} "
                             f"({self.num_updates:,} updates, {self.buffer.num_stored_episodes} stored episodes)")
            if self._fast_path_changes:
                changes = ", ".join(self._fast_path_changes)
                self.logger.info(f"note: the checkpoint's run used other numerics ({changes}); pass compile=... "
                                 "dtype=... to continue with its settings")
        if self.num_envs > 1:
            self.logger.info(f"collecting from {self.num_envs} {cfg.vector_backend} envs (seeds {cfg.seed}.."
                             f"{cfg.seed + self.num_envs - 1}); steps count agent steps over all envs")
            if not self.spec.can_terminate and self.seed_steps < self.num_envs * L:
                self.logger.info(f"note: the first episodes end after {self.num_envs * L:,} agent steps "
                                 f"({self.num_envs} envs x {L}); updates start then, not at seed_steps="
                                 f"{self.seed_steps:,}")

    @property
    def env(self):
        """The first training env (sync backend), for code written against the single-env trainer."""
        return self.envs.envs[0]

    # -- checkpoints -----------------------------------------------------------------------------------------
    def _trainer_state(self, step: int, unstored_steps: int = 0) -> dict:
        return {
            "step": step, "episodes": self.episodes, "num_updates": self.num_updates,
            "elapsed": self.elapsed_before + time.time() - self._t0, "evals": self.evals,
            # With N > 1 envs: agent steps counted in `step` whose (partial) episodes the checkpoint drops.
            "num_envs": self.num_envs, "unstored_steps": unstored_steps,
        }

    def save(self, step: int, unstored_steps: int = 0) -> None:
        state = ckpt_io.make_checkpoint(
            self.agent, self._trainer_state(step, unstored_steps), self.buffer if self.cfg.save_buffer else None
        )
        ckpt_io.atomic_save(state, self.ckpt_path)

    def _restore(self, path: Path) -> int:
        ckpt = ckpt_io.load_file(path)
        ckpt_io.check_compatible(ckpt, self.cfg, self.agent.model)
        saved = ckpt.get("config") or {}
        # Not an error (the weights fit either way), but worth saying: e.g. a run started with the float32 eager
        # default of older versions resumes under compile/dtype=auto.
        self._fast_path_changes = [f"{k}={saved[k]} -> {getattr(self.cfg, k)}"
                                   for k in ("compile", "dtype", "fused_kernels")
                                   if k in saved and saved[k] != getattr(self.cfg, k)]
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
        if self.cfg.eval_episodes == 0:
            return
        video: list | None = [] if self.cfg.save_video else None
        # Evaluation plans for one state, which resets the agent's (H, N, A) warm-start means: keep them for the
        # training envs, which are mid-episode when N > 1.
        warm_start = self.agent.plan_mean
        metrics = evaluate(self.agent, self.eval_env, self.cfg.eval_episodes, video=video,
                           task=0 if self.task_ids is not None else None)
        self.agent.plan_mean = warm_start
        row = {"agent_step": step, "episode": self.episodes, **metrics, "elapsed_time": self._elapsed()}
        self.evals.append(row)
        self.logger.log_eval(row)
        if video:
            from .video import save_video

            save_video(video, self.run_dir / "videos" / f"eval_{step}.mp4")

    def _next_eval_step(self) -> int:
        """The first eval_freq multiple not yet evaluated (0 for a fresh run; after the last eval on resume)."""
        if not self.evals:
            return 0
        return (max(e["agent_step"] for e in self.evals) // self.cfg.eval_freq + 1) * self.cfg.eval_freq

    def _new_episode(self, obs: np.ndarray) -> dict[str, list]:
        a_nan = np.full(self.spec.action_dim, np.nan, dtype=np.float32)
        return {"obs": [to_tensor(obs)], "action": [torch.from_numpy(a_nan)], "reward": [float("nan")],
                "terminated": [0.0]}

    def _finish_episode(self, ep: dict[str, list]) -> dict[str, torch.Tensor]:
        out = {
            "obs": torch.stack(ep["obs"]),
            "action": torch.stack(ep["action"]).float(),
            "reward": torch.tensor(ep["reward"], dtype=torch.float32),
            "terminated": torch.tensor(ep["terminated"], dtype=torch.float32),
        }
        if self.task_ids is not None:
            out["task"] = torch.zeros(len(ep["obs"]), dtype=torch.long)
        return out

    def _unstored_steps(self, slots: list[_EnvSlot], step: int) -> int:
        """Agent steps before ``step`` in episodes not (yet) in the buffer: what a checkpoint at ``step`` drops."""
        return sum((step - s.start) // self.num_envs for s in slots if s.ep) if self.num_envs > 1 else 0

    def train(self) -> TrainResult:
        cfg, agent, envs, N = self.cfg, self.agent, self.envs, self.num_envs
        self._t0 = time.time()
        interrupted = False
        prev_handler = signal.getsignal(signal.SIGTERM)
        # SIGTERM (e.g. a job scheduler) is handled like Ctrl-C: save a checkpoint, then stop.
        signal.signal(signal.SIGTERM, _raise_interrupt)
        step = self.step
        slots = [_EnvSlot(step) for _ in range(N)]
        next_eval = self._next_eval_step()
        # Checkpoint opportunities: episode boundaries with one env, every vector step with N > 1.
        last_opportunity = step
        metrics: list[dict[str, torch.Tensor]] = []  # of the updates since the last train.csv row
        first_reset = True
        try:
            while step <= cfg.steps:
                ended = [i for i, s in enumerate(slots) if s.done]
                if step >= next_eval and (N > 1 or ended):
                    self._eval(step)
                    next_eval = (step // cfg.eval_freq + 1) * cfg.eval_freq
                finished = [i for i in ended if slots[i].ep and step > slots[i].start]
                if finished:
                    means = _metric_means(metrics)
                    metrics = []
                    for i in finished:
                        self.buffer.add(self._finish_episode(slots[i].ep))
                        slots[i].ep = {}
                        self.episodes += 1
                        self._log_episode(step, slots[i], means, env=i if N > 1 else None)
                if finished or N > 1:
                    if cfg.save_agent and (step // cfg.steps_per_checkpoint
                                           > last_opportunity // cfg.steps_per_checkpoint):
                        self.save(step, self._unstored_steps(slots, step))
                    last_opportunity = step
                if ended:
                    # Seed the first reset of this (possibly resumed) process; later resets continue each env's RNG.
                    seeds = [cfg.seed + i + self.episodes if first_reset else None for i in ended]
                    first_reset = False
                    for i, obs in zip(ended, envs.reset(ended, seeds), strict=True):
                        slots[i].begin(self._new_episode(obs), step)
                if step <= self.seed_steps and self.num_updates == 0:
                    actions = [torch.from_numpy(a).float() for a in envs.sample_actions()]
                else:
                    obs = torch.stack([s.ep["obs"][-1] for s in slots])  # (N, *obs_shape)
                    t0 = torch.tensor([s.t == 0 for s in slots])  # (N,): warm start except at an env's first step
                    actions = list(agent.act(obs, t0=t0, task=self.task_ids))  # one batched planning call
                for i, (s, action, result) in enumerate(zip(slots, actions, envs.step([a.numpy() for a in actions]),
                                                            strict=True)):
                    obs, reward, terminated, truncated, info = result
                    if terminated and not agent.episodic:
                        raise RuntimeError(
                            f"task {cfg.task} terminated at step {s.t + 1} of an episode"
                            f"{f' (env {i})' if N > 1 else ''} but episodic=false: rerun with episodic=true "
                            "(termination head and termination-aware targets)"
                        )
                    s.record(to_tensor(obs), action, reward, terminated, truncated, info)
                # UTD 1 per agent step: each of this vector step's agent steps step..step+N-1 at or after
                # seed_steps (and at most steps) gets one update; the first of the run gets the seed_steps
                # pretraining updates instead. Steps taken before the buffer can sample get none (as the reference).
                counted = min(step + N, cfg.steps + 1) - max(step, self.seed_steps)
                if counted > 0 and self.buffer.can_sample():
                    pretrain = self.num_updates == 0 and self.seed_steps > 0
                    n = self.seed_steps + counted - 1 if pretrain else counted
                    for _ in range(n):
                        metrics.append(agent.update(self.buffer.sample()))
                    self.num_updates += n
                    for s in slots:
                        s.updates += n
                step += N
                self.logger.progress(step, f"| episodes {self.episodes} | updates {self.num_updates:,}")
            if N > 1 and next_eval <= cfg.steps:
                # The last eval_freq multiple fell inside the last vector step (N does not divide steps).
                self._eval(cfg.steps)
        except KeyboardInterrupt:
            interrupted = True
            # One env: the partial episode is dropped and the checkpoint resumes at the start of that episode.
            # N > 1: the checkpoint is at the start of the interrupted vector step; partial episodes are dropped.
            saved = slots[0].start if N == 1 else min(step, cfg.steps)
            if cfg.save_agent:
                self.save(saved, self._unstored_steps(slots, saved))
            self.logger.info(f"\ninterrupted at agent step {step:,}; checkpoint written at step "
                             f"{saved:,}: rerun the same command with resume=true to continue")
        except BaseException:
            self.logger.close()
            raise
        finally:
            signal.signal(signal.SIGTERM, prev_handler)
            envs.close()
        # The reference loop takes steps + 1 env steps; the last one starts an episode that is dropped (with N > 1
        # envs, the last vector step's agent steps beyond steps are dropped likewise).
        step = min(step, cfg.steps)
        if not interrupted and cfg.save_agent:
            self.save(step, self._unstored_steps(slots, step))
            ckpt_io.atomic_save(ckpt_io.make_checkpoint(agent, self._trainer_state(step)),
                                self.run_dir / "models" / "final.pt")
        self.logger.close()
        return TrainResult(agent, step, self.num_updates, self.episodes, self.evals,
                           self.run_dir, interrupted)

    def _log_episode(self, step: int, slot: _EnvSlot, means: dict[str, float], env: int | None) -> None:
        wall = max(time.time() - slot.wall, 1e-9)
        row: dict = {"agent_step": step, "episode": self.episodes}
        if env is not None:
            row["env"] = env
        row.update({
            "episode_reward": slot.reward, "episode_success": float(slot.info.get("success", 0.0)),
            "episode_length": slot.t, "episode_terminated": float(bool(slot.terminated)),
            "num_updates": self.num_updates,
            # Over all envs: during this episode's t vector steps the N envs took N * t agent steps.
            "agent_steps_per_second": self.num_envs * slot.t / wall,
            "updates_per_second": slot.updates / wall, "elapsed_time": self._elapsed(),
        })
        row.update(means)
        self.logger.log_train(row)


def _metric_means(metrics: list[dict[str, torch.Tensor]]) -> dict[str, float]:
    """Mean of each update metric; one host sync for all of them (stack on device, then read back)."""
    if not metrics:
        return {}
    keys = list(metrics[0])
    means = torch.stack([torch.stack([m[k].float() for m in metrics]).mean() for k in keys]).tolist()
    return dict(zip(keys, means, strict=True))


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def train(cfg: Config) -> TrainResult:
    """Train an agent on ``cfg.task``: online for single tasks (:class:`OnlineTrainer`), offline from the dataset for
    the task sets mt30/mt80 (:class:`tdmpc2.offline.OfflineTrainer`), as the reference's train.py."""
    if cfg.multitask:
        from .offline import OfflineTrainer

        return OfflineTrainer(cfg).train()
    return OnlineTrainer(cfg).train()


__all__ = ["EnvSpec", "OnlineTrainer", "TrainResult", "evaluate", "evaluate_tasks", "train"]
