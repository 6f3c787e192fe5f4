"""Online single-task training loop (spec §6.1, §2.9) from one or N vectorized environments, with evaluation,
logging, checkpoints and resume."""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from . import checkpoint as ckpt_io
from . import distributed
from .agent import TDMPC2, resolve_fast_path
from .buffer import ReplayBuffer
from .config import Config, ConfigError, seed_steps_for
from .envs import EnvSpec, make_env
from .envs.vector import SyncVectorEnv, make_vector_env
from .evaluation import _evaluate_side_by_side, evaluate, evaluate_tasks, normalized_score  # noqa: F401
from .logger import Logger
from .runs import (
    MetricSums,
    NonFiniteError,
    RunLock,
    TrainResult,
    _metric_means,
    eval_seed,
    nonfinite_parts,
    reset_seed,
    set_seed,
    to_tensor,
)
from .stop import StopRequest

CHECKPOINT_NAME = "checkpoint.pt"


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
    ``checkpoint_freq`` agent steps and when the run is stopped.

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

    Periodic checkpoints with N > 1: the envs are never all between episodes, so a checkpoint at agent step ``s``
    (a vector step start, the first at or after each ``checkpoint_freq``) stores every episode finished by ``s``
    and drops the episodes in progress; ``step``, updates, evals and logs are all those at ``s`` and the
    transitions of the dropped partial episodes, counted in ``s`` but not stored, are recorded as
    ``unstored_steps`` (lost only if the run is then killed).

    Stopping (SIGINT, SIGTERM or ``self.stop.request()``; see :mod:`tdmpc2.stop`): the loop stops at its next safe
    point (after the agent step, update or evaluation episode in progress), ends every episode in progress there
    (stored as truncated, with its train.csv row, so nothing is dropped and every counter matches the buffer),
    writes the checkpoint and returns. Updates still owed by a stopped agent step (e.g. during the ``seed_steps``
    pretraining updates) are recorded as ``pending_updates`` and run first on resume; an evaluation cut short is
    not recorded and runs again on resume. A resumed run resets its envs with the seeds an uninterrupted run would
    use (:func:`reset_seed`); stopped at an episode boundary it continues exactly as the uninterrupted run.

    Data-parallel (``torchrun --nproc_per_node=R``, :mod:`tdmpc2.distributed`): every rank runs this loop with its
    own ``num_envs`` envs (seeds ``seed + RANK_SEED_STRIDE * rank + i``), replay buffer, batches of ``batch_size``
    and UTD, so one update step learns from R x ``batch_size`` slices and the job collects R x ``steps`` agent steps
    in all (``steps`` and the counters are per rank). Evaluations and periodic checkpoints follow the rule of
    N > 1 envs above (at vector step starts, the same steps on every rank), even with one env per rank. Rank 0
    evaluates (the others wait) and writes the run folder (logs of its own episodes, evaluations, videos, the
    checkpoint with the weights); rank r > 0 keeps its buffer in ``<run dir>/rank<r>/buffer`` and its own state
    (counters, RNGs, buffer index; no weights) in ``<run dir>/rank<r>/models/checkpoint.pt``, written at the same
    steps, so a resume continues every rank where it was.

    Non-finite numbers (``nonfinite``): an env's NaN/inf observation, reward or (planned or random) action stops
    the run with :class:`NonFiniteError` naming the task, episode and step, after a checkpoint of the state before
    that step; ``nonfinite=skip_episode`` drops that episode with a warning instead. A non-finite loss or gradient
    norm in an update (flagged on the device, read once per finished episode and before every checkpoint) stops
    the run with :class:`NonFiniteError` and writes no checkpoint, so the last good one is kept.
    """

    def __init__(self, cfg: Config, stop: StopRequest | None = None) -> None:
        if cfg.multitask:
            raise ConfigError(f"task={cfg.task} is a multitask set: online training is single-task; train it "
                              "offline from its dataset (tdmpc2.offline.OfflineTrainer, `tdmpc2 train` picks it)")
        # compile/dtype "auto" resolved here, so config.json and the logs record what ran.
        cfg = resolve_fast_path(cfg)
        from .finetune import resolve_finetune

        cfg, pretrained = resolve_finetune(cfg)  # finetune=PATH: a multitask model, finetuned on this task
        self.cfg = cfg
        self.stop = stop if stop is not None else StopRequest()
        self.num_envs = cfg.num_envs
        self.run_dir = cfg.run_dir
        self.ckpt_path = self.run_dir / "models" / CHECKPOINT_NAME
        # Data-parallel (see the class docstring); single process: dist None, rank 0, seed = cfg.seed.
        self.dist = distributed.current()
        self.rank = self.dist.rank if self.dist is not None else 0
        self.seed = distributed.rank_seed(cfg.seed, self.rank)
        if self.dist is not None:
            self.stop.defer(self.dist.any_rank, announce=self.dist.is_main)
        # Evaluations and checkpoints at vector step starts (the same steps on every rank), not episode boundaries.
        self._vector_schedule = self.num_envs > 1 or self.dist is not None
        self._all_can_sample = False  # data-parallel: every rank's buffer holds a full slice (then stays so)
        self.rank_dir = self.run_dir if self.rank == 0 else self.run_dir / f"rank{self.rank}"
        self.state_path = self.rank_dir / "models" / CHECKPOINT_NAME  # rank 0: ckpt_path
        # One training process per run folder (each rank its own), held until train() returns.
        self._lock = RunLock(self.rank_dir)
        try:
            self._build(cfg, pretrained)
        except BaseException:
            self._lock.release()
            raise

    def _build(self, cfg: Config, pretrained: dict | None) -> None:
        """The rest of ``__init__``, once the run folder is held: envs, agent, buffer, resume, logger."""
        set_seed(self.seed)
        # Env i: make_env seed and action-space seed cfg.seed + i (N = 1: exactly the single env of before).
        self.envs = make_vector_env(cfg if self.rank == 0 else cfg.replace(seed=self.seed))
        self.spec = self.envs.spec
        # A separate evaluation env, so evaluations do not perturb the training episode stream.
        self.eval_env, _ = make_env(cfg, seed=cfg.seed + 1_000_003)
        self.agent = TDMPC2(cfg, self.spec)
        # A task-conditioned agent (finetuning a multitask model) sees task id 0 throughout.
        self.task_ids = torch.zeros(self.num_envs, dtype=torch.long) if self.spec.multitask else None
        # Finetuning: the env takes the set's padded action size; entries beyond the task's own are zero in every
        # action that is stepped and stored (the model masks its own; the seed phase's random draws need it too).
        self.action_mask = None
        if self.spec.multitask:
            self.action_mask = (torch.arange(self.spec.action_dim) < self.spec.action_dims[0]).float()
        resuming = cfg.resume and ckpt_io.checkpoint_exists(self.ckpt_path)
        if pretrained is not None and not resuming:
            from .finetune import load_pretrained

            load_pretrained(self.agent.model, pretrained, cfg)
        self.seed_steps = seed_steps_for(cfg, self.spec.episode_length)
        # buffer_size counts transitions (as the reference's rows, capped by steps); each stored episode also
        # has one observation-only row and storage may leave up to one episode unused when it wraps.
        L = self.spec.episode_length
        transitions = min(cfg.buffer_size, cfg.steps + 1)
        capacity = transitions + transitions // L + 2 * (L + 1)
        # save_buffer: the buffer's rows live in memory-mapped files of the run folder, written as episodes end.
        store = self.rank_dir / "buffer" if cfg.save_buffer and cfg.save_agent else None
        # obs=rgb: stacks of RGB frames, stored by their newest frame (a third of the memory; same batches).
        frames = self.spec.obs_shape[0] // 3 if cfg.obs == "rgb" and len(self.spec.obs_shape) == 3 else 1
        self.buffer = ReplayBuffer(capacity, cfg.horizon, cfg.batch_size, cfg.buffer_sampling, seed=self.seed,
                                   store=store, frames=frames)
        self.step = 0
        self.episodes = 0
        self.num_updates = 0
        self.pending_updates = 0  # owed by the last agent step of a stopped run; done first on resume
        self.env_resets: list[int] | None = [0] * self.num_envs  # resets of each env so far (None: old checkpoint)
        self.elapsed_before = 0.0  # wall time of earlier (resumed) segments
        self.evals: list[dict] = []
        self.eval_progress: dict | None = None  # {"agent_step", "episodes"}: an evaluation a stop cut short
        self._t0 = time.time()
        resume_step = None
        notes: list[str] = []  # said once the logger exists
        if resuming and store is not None:
            self._unpack_frames(store)
        if resuming:
            resume_step, notes = self._restore(self.ckpt_path)
        last_eval = max((e["agent_step"] for e in self.evals), default=-1) if resume_step is not None else None
        # Rank r > 0 writes its own train.csv into its folder (its episodes, its batches' losses); rank 0 the rest.
        self.logger = Logger(cfg, self.rank_dir, cfg.steps, self.spec.action_repeat, resume_step=resume_step,
                             has_success=self.spec.has_success, rank=self.rank, eval_resume_step=last_eval)
        if resume_step is not None:
            self.logger.info(f"resumed from {self._resumed_from} at agent step {self.step:,} "
                             f"({self.num_updates:,} updates, {self.buffer.num_stored_episodes} stored episodes)")
        for note in notes:
            self.logger.info(note)
        if self.num_envs > 1:
            self.logger.info(f"collecting from {self.num_envs} {cfg.vector_backend} envs (seeds {cfg.seed}.."
                             f"{cfg.seed + self.num_envs - 1}); steps count agent steps over all envs")
            if not self.spec.can_terminate and self.seed_steps < self.num_envs * L:
                self.logger.info(f"note: the first episodes end after {self.num_envs * L:,} agent steps "
                                 f"({self.num_envs} envs x {L}); updates start then, not at seed_steps="
                                 f"{self.seed_steps:,}")
        if self.dist is not None:
            self.logger.info(f"data-parallel: {self.dist.world_size} processes on {self.dist.device.type}, each with "
                             f"its own {self.num_envs} env(s) and batches of {cfg.batch_size} (global batch "
                             f"{self.dist.world_size * cfg.batch_size}); rank r seeds seed + "
                             f"{distributed.RANK_SEED_STRIDE} r")
            self.agent.enable_distributed(self.dist)  # rank 0's weights everywhere

    def _unpack_frames(self, store: Path) -> None:
        """A pixel buffer carried without its frames (``tdmpc2 buffer pack``; :mod:`tdmpc2.carry`): render them
        again from the stored actions before the buffer is loaded."""
        from . import carry

        if not carry.needs_unpack(store):
            return
        doc = carry.read_frames_file(store) or {}
        rows = sum(int(e["rows"]) for e in doc.get("episodes", []))
        print(f"{store} has no obs.bin: re-rendering its {rows:,} frames from the stored actions "
              f"({len(doc.get('episodes', []))} episodes, each checked against its hash) ...", file=sys.stderr,
              flush=True)
        settings = dataclasses.asdict(self.cfg)
        ranks = self.dist.world_size if self.dist is not None else 1  # each rank unpacks its own buffer
        try:
            report = carry.unpack_store(store, settings, workers=max(1, (os.cpu_count() or 1) // ranks))
        except carry.CarryError as e:
            raise ConfigError(f"{e}. Without its frames the buffer cannot be used: restore obs.bin, or start the "
                              "run again (resume=false)") from None
        print(report.summary("unpacked"), file=sys.stderr, flush=True)

    @property
    def env(self) -> gym.Env:
        """The first training env (sync backend), for code written against the single-env trainer."""
        if not isinstance(self.envs, SyncVectorEnv):
            raise AttributeError("the envs of vector_backend=async live in worker processes")
        return self.envs.envs[0]

    # -- checkpoints -----------------------------------------------------------------------------------------
    def _action_rng(self) -> list | None:
        """The seed-phase action samplers' RNG states (sync envs; async workers keep theirs)."""
        envs = getattr(self.envs, "envs", None)
        if envs is None:
            return None
        return [env.action_space.np_random.bit_generator.state for env in envs]

    def _trainer_state(self, step: int, unstored_steps: int = 0) -> dict:
        return {
            "step": step, "episodes": self.episodes, "num_updates": self.num_updates,
            "elapsed": self._elapsed(), "evals": self.evals,
            # With N > 1 envs: agent steps counted in `step` whose (partial) episodes the checkpoint drops.
            "num_envs": self.num_envs, "unstored_steps": unstored_steps,
            "pending_updates": self.pending_updates, "env_resets": self.env_resets,
            "action_rng": self._action_rng(),
            # the episodes of an evaluation that a stop cut short, which the resumed run continues after
            "eval_progress": self.eval_progress,
        }

    def save(self, step: int, unstored_steps: int = 0) -> None:
        """Write the resume checkpoint (the one before is kept as checkpoint.prev.pt). Refused (NonFiniteError)
        when an update since the last check was non-finite: the last good checkpoint stays."""
        self._check_updates(step)
        if self.rank != 0:  # this rank's own state, without the weights (rank 0's checkpoint has them)
            ckpt_io.save_rotating({
                "format": ckpt_io.FORMAT, "version": ckpt_io.VERSION, "rank": self.rank,
                "trainer": self._trainer_state(step, unstored_steps), "rng": ckpt_io.rng_state(),
                "buffer": self.buffer.state_dict() if self.cfg.save_buffer else None,
            }, self.state_path)
            return
        state = ckpt_io.make_checkpoint(
            self.agent, self._trainer_state(step, unstored_steps), self.buffer if self.cfg.save_buffer else None
        )
        ckpt_io.save_rotating(state, self.ckpt_path)

    def _restore(self, path: Path) -> tuple[int, list[str]]:
        ckpt, self._resumed_from, notes = ckpt_io.load_latest(path)
        ckpt_io.check_compatible(ckpt, self.cfg, self.agent.model)
        saved = ckpt.get("config") or {}
        changes = ckpt_io.changed_settings(saved, self.cfg)
        # Not an error (the weights fit either way), but worth saying: e.g. a longer `steps`, another eval_freq,
        # or a run started with the float32 eager default of older versions resuming under compile/dtype=auto.
        if changes:
            notes.append("note: settings changed since the checkpoint: " + "; ".join(changes))
        self.agent.load_state_dict(ckpt["agent"])
        if self.rank != 0:
            ckpt = self._rank_state(ckpt["trainer"], notes)
        t = ckpt["trainer"]
        self.step, self.episodes, self.num_updates = t["step"], t["episodes"], t["num_updates"]
        self.elapsed_before, self.evals = t["elapsed"], list(t["evals"])
        self.pending_updates = t.get("pending_updates", 0)
        self.eval_progress = t.get("eval_progress")
        resets = t.get("env_resets")
        self.env_resets = list(resets) if resets is not None and len(resets) == self.num_envs else None
        if ckpt.get("buffer") is not None:
            try:
                self.buffer.load_state_dict(ckpt["buffer"])
            except (FileNotFoundError, ValueError) as e:
                notes.append(f"warning: {e}; learning restarts from an empty replay buffer")
            if self.buffer.dropped_on_load:
                notes.append(f"warning: {self.buffer.dropped_on_load} stored episodes were overwritten after the "
                             "checkpoint (the run was killed): resuming without them")
            if not self.buffer.has_weights:  # a checkpoint of an earlier version: find the episodes stops cut short
                cut = self.buffer.infer_cut_weights(self.spec.episode_length)
                if cut:
                    notes.append(f"{cut} stored episode(s) cut short by earlier stops are now drawn by their length "
                                 "in sampling, as a stopped run stores them now")
        elif self.num_updates > 0 or self.step > 0:
            notes.append("warning: the checkpoint has no replay buffer (save_buffer=false): learning restarts from "
                         "an empty buffer (updates wait for the first episode)")
        rng = t.get("action_rng")
        envs = getattr(self.envs, "envs", None)
        if rng is not None and envs is not None and len(rng) == len(envs):
            for env, state in zip(envs, rng, strict=True):
                env.action_space.np_random.bit_generator.state = state
        ckpt_io.set_rng_state(ckpt["rng"])
        return self.step, notes

    def _rank_state(self, main: dict, notes: list[str]) -> dict:
        """Rank r > 0: its own state file (the latest, else the one before) of the step of rank 0's checkpoint
        (``main``: its trainer state). None of that step (the job was killed between the ranks' writes): this rank
        continues from rank 0's counters with an empty buffer and fresh episodes."""
        for path in (self.state_path, ckpt_io.previous_path(self.state_path)):
            if not path.is_file():
                continue
            try:
                state = ckpt_io.load_file(path)
            except ckpt_io.CheckpointError as e:
                notes.append(f"warning: rank {self.rank}: {e}")
                continue
            if state.get("trainer", {}).get("step") == main["step"]:
                return state
        notes.append(f"warning: rank {self.rank} has no saved state at agent step {main['step']:,} (in "
                     f"{self.state_path.parent}): it continues from rank 0's counters with an empty replay buffer")
        trainer = {**main, "episodes": 0, "env_resets": None, "action_rng": None, "unstored_steps": 0}
        return {"trainer": trainer, "rng": ckpt_io.rng_state(), "buffer": None}

    # -- loop ------------------------------------------------------------------------------------------------
    def _elapsed(self) -> float:
        return self.elapsed_before + time.time() - self._t0

    def _eval(self, step: int) -> bool:
        """Evaluate at agent step ``step`` and log it; False when a stop cut it short (nothing is recorded then:
        the resumed run evaluates this step again). Data-parallel: rank 0 evaluates while the others wait for its
        result, which every rank records (and a stop that cut it short is then agreed by all)."""
        if self.dist is None:
            return self._evaluate(step, self.stop)
        return self.dist.evaluate_on_main(lambda stop: self._evaluate(step, stop), self.evals, self.stop)

    def _evaluate(self, step: int, stop: StopRequest) -> bool:
        """:meth:`_eval` in this process (``stop``: what abandons it). A stop keeps the episodes finished before
        it (``eval_progress``, in the checkpoint written next) and the random states after the last of them, so
        the resumed run continues the evaluation with the next episode, exactly as an uninterrupted run would;
        only the episode in progress runs again (a final evaluation of a 5M pixel model is hours here)."""
        episodes = self.cfg.eval_episodes
        if step >= self.cfg.steps and self.cfg.final_eval_episodes is not None:
            episodes = self.cfg.final_eval_episodes
        if episodes == 0:
            return True
        video: list | None = [] if self.cfg.save_video else None
        # Evaluation plans for one state, which resets the agent's (H, N, A) warm-start means: keep them for the
        # training envs, which are mid-episode when N > 1.
        warm_start = self.agent.plan_mean
        seed = eval_seed(self.cfg.seed, step)
        progress = self.eval_progress
        finished = list(progress["episodes"]) if progress and progress["agent_step"] == step else []
        # Planning draws from the global RNGs: a stop that cuts the evaluation short puts back their state after
        # the last finished episode, so the checkpoint written next holds it (with those episodes) and the
        # resumed run, which continues this evaluation, goes on exactly as an uninterrupted one.
        rng = ckpt_io.rng_state()

        def on_episode(_i: int, result: dict) -> None:
            nonlocal rng
            finished.append(result)
            rng = ckpt_io.rng_state()

        metrics = evaluate(self.agent, self.eval_env, episodes, seed=seed, video=video,
                           task=0 if self.task_ids is not None else None, stop=stop, abandon=True,
                           finished=finished, on_episode=on_episode)
        self.agent.plan_mean = warm_start
        if metrics.pop("episodes") < episodes:
            ckpt_io.set_rng_state(rng)
            self.eval_progress = {"agent_step": step, "episodes": finished} if finished else None
            return False
        self.eval_progress = None
        row = {"agent_step": step, "episode": self.episodes, **metrics, "eval_episodes": episodes,
               "elapsed_time": self._elapsed()}
        self.evals.append(row)
        self.logger.log_eval(row)
        if video:
            from .video import save_video

            path = save_video(video, self.run_dir / "videos" / f"eval_{step}.mp4")
            # TensorBoard / W&B, at the eval row's step (environment frames)
            self.logger.log_video(video, path, step * self.spec.action_repeat)
        return True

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
        return sum((step - s.start) // self.num_envs for s in slots if s.ep) if self._vector_schedule else 0

    def _store_episodes(self, step: int, slots: list[_EnvSlot], which: list[int], metrics: MetricSums,
                        cut: bool = False) -> None:
        """Episodes of envs ``which`` into the buffer, each with its train.csv row (metrics: the updates since the
        last row, emptied here). ``cut``: episodes a stop ends early, stored with the sampling weight of their
        share of a whole episode (see :meth:`ReplayBuffer.add`)."""
        means = _metric_means(metrics)
        metrics.clear()
        self._check_updates(step, means)
        means.update(self.agent.plan_stats())
        for i in which:
            episode = self._finish_episode(slots[i].ep)
            steps = int(episode["obs"].shape[0]) - 1
            weight = min(1.0, steps / self.spec.episode_length) if cut else 1.0
            self.buffer.add(episode, weight=weight)
            slots[i].ep = {}
            self.episodes += 1
            self._log_episode(step, slots[i], means, env=i if self.num_envs > 1 else None)

    def _check_updates(self, step: int, means: dict[str, float] | None = None) -> None:
        """Raise NonFiniteError if an update since the last check had a non-finite loss or gradient norm (one host
        sync; called once per stored episode batch and before every checkpoint)."""
        bad = self.agent.nonfinite_updates()
        if bad:
            last = "" if not self.ckpt_path.is_file() else f"; the last good checkpoint is {self.ckpt_path}"
            raise NonFiniteError(
                f"task {self.cfg.task}: non-finite {', '.join(bad)} in an update before agent step {step:,} (update "
                f"{self.num_updates:,} or earlier since the last check); the run stops without saving{last}. Lower "
                "lr or check the environment's rewards and observations")

    def _reset_seeds(self, ended: list[int]) -> list[int | None]:
        if self.env_resets is None:  # resumed from a checkpoint of an earlier version: its seeding
            self.env_resets = [0] * self.num_envs
            return [self.seed + i + self.episodes for i in ended]
        return [reset_seed(self.seed + i, self.env_resets[i]) for i in ended]

    def _reset(self, ended: list[int], step: int, slots: list[_EnvSlot], metrics: MetricSums) -> None:
        """Start the next episode of envs ``ended``. A non-finite first observation is an error, or with
        nonfinite=skip_episode that episode is dropped and the env reset again (a few times at most)."""
        todo = list(ended)
        for _ in range(10):
            seeds = self._reset_seeds(todo)
            resets = self.env_resets
            assert resets is not None  # set by _reset_seeds
            again = []
            for i, obs in zip(todo, self.envs.reset(todo, seeds), strict=True):
                resets[i] += 1
                slots[i].begin(self._new_episode(obs), step)
                if nonfinite_parts(obs):
                    slots[i].t = -1  # reported as step 0: the reset
                    self._nonfinite(step, slots, metrics, i, ["initial observation"])
                    again.append(i)
            if not again:
                return
            todo = again
        raise NonFiniteError(f"task {self.cfg.task}: 10 resets in a row gave non-finite initial observations")

    def _can_update(self) -> bool:
        """The buffer can be sampled; data-parallel: every rank's can (they update together)."""
        if self.dist is None:
            return self.buffer.can_sample()
        if not self._all_can_sample:
            self._all_can_sample = not self.dist.any_rank(not self.buffer.can_sample(), "checking the buffers")
        return self._all_can_sample

    def _run_updates(self, n: int, metrics: MetricSums, slots: list[_EnvSlot]) -> int:
        """Up to ``n`` updates, checking the stop flag between them (a safe point: an update is never half-applied);
        returns how many are still owed. The first always runs, so an agent step with one update (one env after
        the seed phase) stops after its update and the resumed run samples exactly what an uninterrupted one would;
        a stop within a batch of updates (the seed_steps pretraining, N envs) leaves the rest owed."""
        done = 0
        while done < n and not (done and self.stop.agree()):
            metrics.append(self.agent.update(self.buffer.sample()))
            done += 1
        self.num_updates += done
        for s in slots:
            s.updates += done
        return n - done

    def _save_stopped(self, step: int, slots: list[_EnvSlot], metrics: MetricSums) -> None:
        """Checkpoint at a safe point: every episode in progress ends here (stored as truncated, logged)."""
        open_eps = [i for i, s in enumerate(slots) if s.ep and len(s.ep["obs"]) > 1]
        if open_eps:
            self._store_episodes(step, slots, open_eps, metrics, cut=True)
        for s in slots:
            s.ep, s.done = {}, True
        if self.cfg.save_agent:
            self.save(step)

    def _nonfinite(self, step: int, slots: list[_EnvSlot], metrics: MetricSums, i: int, what: list[str]) -> None:
        """Env ``i`` gave a non-finite ``what`` in the vector step starting at ``step`` (nothing of it recorded)."""
        s = slots[i]
        env = f" (env {i})" if self.num_envs > 1 else ""
        where = (f"task {self.cfg.task}{env}: non-finite {' and '.join(what)} at step {s.t + 1} of episode "
                 f"{self.env_resets[i] if self.env_resets else self.episodes + 1} (agent step {step + i:,})")
        if "action" in what:
            self._check_updates(step)  # NaN actions usually mean NaN weights: say so instead
        if self.cfg.nonfinite == "skip_episode":
            self.logger.info(f"warning: {where}: episode dropped (nonfinite=skip_episode), {s.t} steps not stored")
            s.ep, s.done = {}, True
            return
        saved = ""
        if self.cfg.save_agent:
            self._save_stopped(step, slots, metrics)
            saved = f"; checkpoint of the state before it at agent step {step:,}: {self.ckpt_path}"
        raise NonFiniteError(f"{where}{saved}. Fix the environment, or pass nonfinite=skip_episode to drop such "
                             "episodes")

    def train(self) -> TrainResult:
        """Train to ``steps`` agent steps (or until a stop); the run folder is given up when it returns (and taken
        again by a later call: a trainer can be trained on, e.g. after raising ``cfg.steps``)."""
        self._lock.acquire()
        try:
            return self._train()
        finally:
            self._lock.release()

    def _train(self) -> TrainResult:
        cfg, agent, envs, N = self.cfg, self.agent, self.envs, self.num_envs
        self._t0 = time.time()
        stop = self.stop
        step = self.step
        slots = [_EnvSlot(step) for _ in range(N)]
        next_eval = self._next_eval_step()
        # Checkpoint opportunities: episode boundaries with one env, every vector step with N > 1.
        last_opportunity = step
        metrics = MetricSums()  # of the updates since the last train.csv row
        forced = False
        try:
            with stop.handle_signals():
                if not stop and step <= cfg.steps:
                    where = (f"at agent step {step:,}: the checkpoint {self.ckpt_path} is current" if step
                             else "before the first agent step: nothing to save")
                    with stop.nothing_to_save(f"while compiling, {where}; rerun the same command with resume=true "
                                              "to continue"):
                        agent.warm_up(N)
                if self.pending_updates and not stop:
                    # Owed by the agent step before the stop (e.g. the rest of the seed_steps pretraining updates).
                    self.pending_updates = self._run_updates(self.pending_updates, metrics, slots)
                while step <= cfg.steps and not stop.agree():  # data-parallel: the ranks agree here
                    ended = [i for i, s in enumerate(slots) if s.done]
                    if step >= next_eval and (self._vector_schedule or ended):
                        if not self._eval(step):
                            break  # stopped during the evaluation: it runs again on resume
                        next_eval = (step // cfg.eval_freq + 1) * cfg.eval_freq
                    finished = [i for i in ended if slots[i].ep and step > slots[i].start]
                    if finished:
                        self._store_episodes(step, slots, finished, metrics)
                    if finished or self._vector_schedule:
                        if cfg.save_agent and (step // cfg.steps_per_checkpoint
                                               > last_opportunity // cfg.steps_per_checkpoint):
                            self.save(step, self._unstored_steps(slots, step))
                        last_opportunity = step
                    if ended:
                        self._reset(ended, step, slots, metrics)
                    if step <= self.seed_steps and self.num_updates == 0:
                        actions = [torch.from_numpy(a).float() for a in envs.sample_actions()]
                    else:
                        latest = torch.stack([s.ep["obs"][-1] for s in slots])  # (N, *obs_shape)
                        t0 = torch.tensor([s.t == 0 for s in slots])  # (N,): warm start except at an env's first step
                        actions = list(agent.act(latest, t0=t0, task=self.task_ids))  # one batched planning call
                    if self.action_mask is not None:
                        actions = [a * self.action_mask for a in actions]
                    actions_np = [a.numpy() for a in actions]
                    bad_actions = [i for i, a in enumerate(actions_np) if not np.isfinite(a).all()]
                    for i in bad_actions:
                        self._nonfinite(step, slots, metrics, i, ["action"])
                    results = envs.step(actions_np)
                    # Every env's result is checked before any is recorded, so the checkpoint of a non-finite
                    # error holds the state before this vector step.
                    bad_results = {i: nonfinite_parts(r[0], r[1]) for i, r in enumerate(results)}
                    for i, bad in bad_results.items():
                        if bad and i not in bad_actions:
                            self._nonfinite(step, slots, metrics, i, bad)
                    for i, (s, action, result) in enumerate(zip(slots, actions, results, strict=True)):
                        obs, reward, terminated, truncated, info = result
                        if i in bad_actions or bad_results[i]:
                            continue  # skip_episode: dropped above; the env is reset next
                        if terminated and not agent.episodic:
                            raise RuntimeError(
                                f"task {cfg.task} terminated at step {s.t + 1} of an episode"
                                f"{f' (env {i})' if N > 1 else ''} but episodic=false: rerun with episodic=true "
                                "(termination head and termination-aware targets)"
                            )
                        s.record(to_tensor(obs), action, reward, terminated, truncated, info)
                    # UTD 1 per agent step: each of this vector step's agent steps step..step+N-1 at or after
                    # seed_steps (and at most steps) gets one update; the first of the run gets the seed_steps
                    # pretraining updates instead. Steps taken before the buffer can sample get none (as the
                    # reference).
                    counted = min(step + N, cfg.steps + 1) - max(step, self.seed_steps)
                    if counted > 0 and self._can_update():
                        pretrain = self.num_updates == 0 and self.seed_steps > 0
                        n = self.seed_steps + counted - 1 if pretrain else counted
                        self.pending_updates = self._run_updates(n, metrics, slots)
                    step += N
                    self.logger.progress(step, f"| episodes {self.episodes} | updates {self.num_updates:,}")
                if not stop and next_eval <= cfg.steps:
                    # The last eval_freq multiple was not reached at an episode boundary or vector step start (N
                    # does not divide steps; or episode boundaries moved by a stop mid-episode): evaluate it now.
                    self._eval(cfg.steps)
                if stop:
                    # A safe point: the agent step, update or evaluation episode in progress has completed.
                    self._save_stopped(step, slots, metrics)
                    saved = f"checkpoint {self.ckpt_path} written; " if cfg.save_agent else ""
                    self.logger.info(f"stopped ({stop.reason}) at agent step {step:,} ({self.num_updates:,} "
                                     f"updates); {saved}rerun the same command with resume=true to continue")
        except BaseException as e:
            # A second signal stops at once: KeyboardInterrupt from the handler (or, raised inside compiled code,
            # whatever error it surfaced as). Nothing is saved: the state may be mid-update.
            if not (isinstance(e, KeyboardInterrupt) or stop.forced):
                self.logger.close()
                raise
            forced = True
            self.logger.info(f"\nstopped at once ({stop.reason or 'KeyboardInterrupt'}) at agent step {step:,}; "
                             f"nothing saved now: rerun the same command with resume=true to continue from the "
                             f"last checkpoint")
        finally:
            envs.close()
        interrupted = bool(stop) or forced
        # The reference loop takes steps + 1 env steps; the last one starts an episode that is dropped (with N > 1
        # envs, the last vector step's agent steps beyond steps are dropped likewise).
        step = min(step, cfg.steps)
        if not interrupted and cfg.save_agent:
            self.save(step, self._unstored_steps(slots, step))
            if self.rank == 0:
                ckpt_io.atomic_save(ckpt_io.make_checkpoint(agent, self._trainer_state(step)),
                                    self.run_dir / "models" / "final.pt")
        self.logger.close()
        self.step = step
        return TrainResult(agent, step, self.num_updates, self.episodes, self.evals,
                           self.run_dir, interrupted, forced)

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


def __getattr__(name: str):
    # ``train`` (the online/offline dispatcher) lives in tdmpc2.train, which imports both trainers; it is re-exported
    # here on first use, so that importing this module does not import the offline trainer.
    if name == "train":
        from .train import train

        return train
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# Re-exported for code that imported them from here (they moved to tdmpc2.runs and tdmpc2.evaluation).
__all__ = [
    "EnvSpec", "MetricSums", "NonFiniteError", "OnlineTrainer", "TrainResult", "evaluate", "evaluate_tasks",
    "nonfinite_parts", "normalized_score", "reset_seed", "set_seed", "to_tensor",
    "train",  # noqa: F822 (provided by __getattr__ above)
]
