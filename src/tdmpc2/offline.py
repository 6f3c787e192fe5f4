"""Multitask offline training on the mt30/mt80 datasets (paper §4, "Massively multitask world models"; spec §3.4,
§6.3): ``tdmpc2 train task=mt80 model_size=48 data_dir=/path/to/mt80``.

The datasets are the replay buffers of 240 single-task agents, released as ``chunk_<i>.pt`` files (4 for mt30, 20
for mt80). Each chunk holds N episode rows of T steps (T = 501 for mt30, 101 for mt80): ``obs`` (N, T, D) zero-padded
to the set's largest observation, ``action`` (N, T, 6) zero-padded, ``reward`` (N, T), ``task`` (N, T) task ids and
optionally ``terminated``; step 0 of a row carries the first observation with a dummy action and reward, which is the
row layout of :class:`~tdmpc2.buffer.ReplayBuffer` too. The released chunks are pickled TensorDicts (``pip install
'tdmpc2[datasets]'``); a ``.pt`` file holding a plain dict of those tensors works as well.
"""

from __future__ import annotations

import glob
import json
import time
from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt_io
from . import distributed
from . import tasks as T
from .agent import TDMPC2, resolve_fast_path
from .buffer import ReplayBuffer
from .config import Config, ConfigError
from .datasets import describe_source
from .envs import MissingExtraError, make_env
from .envs.multitask import MultitaskEnv
from .evaluation import evaluate_tasks, normalized_score
from .logger import CountProgress, CSVLog, Logger, note_once
from .runs import MetricSums, NonFiniteError, RunLock, TrainResult, _metric_means, eval_seed, set_seed
from .stop import StopRequest

DATASET_URL = "https://huggingface.co/datasets/nicklashansen/tdmpc2/resolve/main/{name}/chunk_{i}.pt"
NUM_CHUNKS = {"mt30": 4, "mt80": 20}
ROW_LENGTH = {"mt30": 501, "mt80": 101}  # steps per dataset row (episode or episode segment), spec §3.4
KEYS = ("obs", "action", "reward", "task", "terminated")
CHECKPOINT_NAME = "checkpoint.pt"


def download_hint(name: str, data_dir: str | Path) -> str:
    """Where the dataset of a set comes from: the released chunks of mt30/mt80; for a set of your own (``set:...``,
    no released dataset) the format its chunks need."""
    if name not in NUM_CHUNKS:
        tasks = T.set_tasks(name)
        return (f"{T.set_label(name)} is a task set of your own, without a released dataset: put *.pt chunks in the "
                f"released format into {data_dir}, with task ids = positions in the set (0 = {tasks[0]}), obs "
                "zero-padded to the set's largest and actions to its largest action dim")
    n = NUM_CHUNKS[name]
    url = DATASET_URL.format(name=name, i="{0.." + str(n - 1) + "}")
    return f"download the {n} chunks into {data_dir}, e.g.: mkdir -p {data_dir} && cd {data_dir} && wget {url}"


def load_chunk(path: str | Path, mmap: bool = True) -> dict[str, torch.Tensor]:
    """One dataset file as a dict of (N, T, ...) tensors (keys obs, action, reward, task[, terminated]).

    ``mmap``: map the file's tensors instead of reading them (files of the zip format of torch >= 1.6; older
    ones are read), so that they take page cache, not process memory, until copied."""
    try:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
        except RuntimeError as e:
            if not mmap or "zip" not in str(e).lower():
                raise
            obj = torch.load(path, map_location="cpu", weights_only=False)
    except ModuleNotFoundError as e:
        if "tensordict" in str(e):
            raise MissingExtraError(f"{path} is a TensorDict (the released dataset format), which needs the package "
                                    "'tensordict': pip install 'tdmpc2[datasets]'") from e
        raise
    keys = set(obj.keys())
    missing = [k for k in KEYS[:4] if k not in keys]
    if missing:
        raise ValueError(f"{path}: dataset chunks need the keys obs, action, reward, task; missing {missing}")
    return {k: torch.as_tensor(obj[k]) for k in KEYS if k in keys}


def _floating(x: torch.Tensor) -> torch.Tensor:
    return x if x.is_floating_point() else x.float()


def load_dataset(cfg: Config, spec, max_rows: int | None = None) -> ReplayBuffer:
    """All ``*.pt`` chunks of ``cfg.data_dir`` (sorted by name) in one replay buffer of (obs, action, reward,
    terminated, task) rows; each dataset row becomes one stored episode.

    Checks every chunk against the task set (row length, padded obs/action dims, task ids, then the values as
    ``tdmpc2 dataset info`` does) and says what differs. A ``data_dir`` in the episode-store layout of
    ``tdmpc2 dataset convert/export`` is memory-mapped instead (:func:`tdmpc2.datasets.load_buffer`).
    ``max_rows``: stop after this many dataset rows (a quick look at a large set).
    """
    from . import datasets as D

    name = cfg.task
    if cfg.data_dir is None:
        raise ConfigError(f"task={name}: offline training needs data_dir=PATH (the folder of the dataset)")
    data_dir = Path(cfg.data_dir)
    if D.is_dataset(data_dir):  # the episode-store layout of `tdmpc2 dataset convert/export`: memory-mapped
        return D.load_buffer(cfg, spec, max_rows=max_rows)
    files = sorted(glob.glob(str(data_dir / "*.pt")))
    if not files:
        raise ConfigError(f"data_dir={data_dir} has no *.pt dataset chunks; {download_hint(name, data_dir)}")
    facts = D.facts_from_spec(name, spec)
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in KEYS}
    rows = 0
    T = None
    # mt80 is 20 chunks of several GB: loading takes minutes, so each chunk gets a progress line with an ETA.
    progress = CountProgress(len(files), "loading dataset chunk", enabled=cfg.progress)
    progress.update(0, f"{len(files)} files in {data_dir}")
    loaded = 0.0  # GiB kept in memory so far
    for done, f in enumerate(files, 1):
        chunk = load_chunk(f)
        n, t = chunk["reward"].shape[:2]
        if T is None:
            T = t
        obs, action = chunk["obs"], chunk["action"]
        problems = []
        if t != T:
            problems.append(f"rows of {t} steps after rows of {T}")
        if obs.shape[:2] != (n, t) or obs.shape[-1] != spec.obs_shape[0]:
            problems.append(f"obs {tuple(obs.shape)}, expected ({n}, {t}, {spec.obs_shape[0]})")
        if action.shape != (n, t, spec.action_dim):
            problems.append(f"action {tuple(action.shape)}, expected ({n}, {t}, {spec.action_dim})")
        task = chunk["task"].long()
        if task.numel() and (task.min() < 0 or task.max() >= len(spec.tasks)):
            problems.append(f"task ids in [{int(task.min())}, {int(task.max())}], the set has {len(spec.tasks)}")
        if problems:
            raise ValueError(f"{f} does not fit task set {name}: " + "; ".join(problems))
        if max_rows is not None and rows + n > max_rows:
            n = max_rows - rows
            chunk = {k: v[:n] for k, v in chunk.items()}
            task = task[:n]
        # The values, as `tdmpc2 dataset info` checks them: finite, zero padding, one task per row.
        check = D.DatasetCheck(facts)
        D.check_chunk(f, chunk, facts, check)
        check.raise_if_bad(f)
        if check.warnings:  # once per dataset, from the first chunk that has any
            note_once(f"dataset-warnings:{data_dir}", f"{f}: {check.warning_text()}")
        # Floating data keeps its stored precision (the buffer returns float32 batches): float16 chunks of mt80
        # stay half the size of a float32 copy in memory.
        parts["obs"].append(_floating(chunk["obs"]))
        parts["action"].append(_floating(chunk["action"]))
        parts["reward"].append(_floating(chunk["reward"]))
        parts["task"].append(task)
        term = chunk.get("terminated")
        parts["terminated"].append(term.float() if term is not None else torch.zeros(n, t))
        rows += n
        loaded += sum(v[-1].element_size() * v[-1].nelement() for v in parts.values()) / 2**30
        progress.update(done, f"{Path(f).name}: {rows:,} rows, {loaded:.2f} GiB so far")
        if max_rows is not None and rows >= max_rows:
            break
    # One concatenation per key, freeing the chunks as it goes (peak memory: the data plus one key's copy).
    data = {}
    for k in KEYS:
        data[k] = torch.cat(parts.pop(k))
    return ReplayBuffer.from_episodes(data, cfg.horizon, cfg.batch_size, sampling=cfg.buffer_sampling, seed=cfg.seed)


def eval_task_ids(cfg: Config, tasks: tuple[str, ...]) -> list[int] | None:
    """The ids of ``eval_tasks`` within a set's task list (None: every task)."""
    if cfg.eval_tasks is None:
        return None
    try:
        return T.task_list(tasks, cfg.eval_tasks)
    except ValueError as e:
        raise ConfigError(f"eval_tasks={cfg.eval_tasks!r}: {e}") from None


class OfflineTrainer:
    """Multitask offline RL: ``steps`` updates on batches of the dataset, evaluating every ``eval_freq`` updates
    (update 0 included, and the final model when ``steps`` is a multiple of ``eval_freq``) on every task of the set,
    or on those of ``eval_tasks``, with ``eval_episodes`` episodes each.

    Logs ``eval.csv`` (iteration, normalized score, per-task reward and success) and ``train.csv`` (mean update
    metrics every ``eval_freq`` updates, at most every 1,000); checkpoints ``models/<iteration>.pt`` at every
    evaluation after the first (as the reference) and ``models/checkpoint.pt`` for ``resume=true``; the final model
    is ``models/final.pt``. The reference logs the latest single update's metrics; we log their means.

    SIGINT/SIGTERM (see :mod:`tdmpc2.stop`) stop after the update or evaluation episode in progress with a
    checkpoint (an evaluation cut short runs again on resume). A non-finite loss or gradient norm (checked at
    every log row and before every checkpoint) stops the run with :class:`~tdmpc2.runs.NonFiniteError`
    without saving, so the last good checkpoint is kept.

    Data-parallel (``torchrun --nproc_per_node=R``, :mod:`tdmpc2.distributed`): every rank loads the dataset and
    samples its own batches of ``batch_size`` (sampler seed ``seed + RANK_SEED_STRIDE * rank``; after a resume
    ``[seed, step, rank]``), so an update learns from R x ``batch_size`` slices; ``steps`` counts updates, as in one
    process. Rank 0 evaluates (the others wait) and writes the logs and checkpoints; on resume every rank loads
    rank 0's checkpoint.
    """

    def __init__(self, cfg: Config, max_rows: int | None = None, stop: StopRequest | None = None) -> None:
        if not cfg.multitask:
            raise ConfigError(f"offline training is for task sets (mt30, mt80, set:...), not task={cfg.task}")
        if cfg.data_dir is None:
            raise ConfigError(f"task={T.set_label(cfg.task)} trains offline from its dataset: give data_dir=PATH "
                              f"({download_hint(cfg.task, 'PATH')})")
        self.cfg = cfg = resolve_fast_path(cfg)
        self.stop = stop if stop is not None else StopRequest()
        self.run_dir = cfg.run_dir
        self.ckpt_path = self.run_dir / "models" / CHECKPOINT_NAME
        self.dist = distributed.current()
        self.rank = self.dist.rank if self.dist is not None else 0
        if self.dist is not None:
            self.stop.defer(self.dist.any_rank, announce=self.dist.is_main)
        # One training process per run folder, held until train() returns (rank 0 alone writes to it).
        self._lock = RunLock(self.run_dir) if self.rank == 0 else None
        try:
            self._build(cfg, max_rows)
        except BaseException:
            self._release()
            raise

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.release()

    def _build(self, cfg: Config, max_rows: int | None) -> None:
        """The rest of ``__init__``, once the run folder is held: env, agent, dataset, resume, logs."""
        set_seed(distributed.rank_seed(cfg.seed, self.rank))
        env, self.spec = make_env(cfg)  # evaluation env; its sub-envs are built when first evaluated
        if not isinstance(env, MultitaskEnv):  # make_env builds one for every task set
            raise ConfigError(f"offline training needs a task set (mt30, mt80, set:...), got task={cfg.task!r}")
        self.env = env
        self.eval_ids = eval_task_ids(cfg, self.env.tasks)
        self.agent = TDMPC2(cfg, self.spec)
        self.buffer = load_dataset(cfg, self.spec, max_rows=max_rows)
        if self.rank != 0:  # this rank's own batches of the same dataset
            self.buffer.rng = np.random.default_rng(distributed.rank_seed(cfg.seed, self.rank))
        self.step = 0
        self.evals: list[dict] = []
        self.eval_progress: dict | None = None  # {"iteration", "tasks"}: an evaluation a stop cut short
        self.elapsed_before = 0.0
        resumed = cfg.resume and ckpt_io.checkpoint_exists(self.ckpt_path)
        self._t0 = time.time()
        notes: list[str] = []
        if resumed:
            notes = self._restore()
        # The Logger serves the progress line and TensorBoard/W&B; the CSVs here have their own columns.
        self.logger = Logger(cfg.replace(save_csv=False), self.run_dir, cfg.steps, 1, unit="updates", rank=self.rank)
        if self.rank == 0:
            ckpt_io.atomic_write_text(json.dumps(cfg.to_dict(), indent=2, default=str) + "\n",
                                      self.run_dir / "config.json")
        self.csv: dict[str, CSVLog] = {}
        if cfg.save_csv and self.rank == 0:
            for name in ("eval", "train"):
                self.csv[name] = CSVLog(self.run_dir / f"{name}.csv", key="iteration")
                # A fresh run starts empty files; a resumed one drops the rows written after its checkpoint (a
                # killed run), which are produced again. Evaluation rows: those the checkpoint records (an
                # evaluation at the checkpoint's own iteration runs after it).
                keep = self.step
                if name == "eval":
                    keep = max((e["iteration"] for e in self.evals), default=-1)
                self.csv[name].truncate_after(keep if resumed else None)
        self.logger.info(f"{cfg.task}: {self.buffer.num_stored_episodes:,} dataset rows, {len(self.buffer):,} "
                         f"transitions, {describe_source(cfg.data_dir)}; batch_size={cfg.batch_size}"
                         + (f"; resumed at update {self.step:,}" if resumed else ""))
        for note in notes:
            self.logger.info(note)
        if self.dist is not None:
            self.logger.info(f"data-parallel: {self.dist.world_size} processes on {self.dist.device.type}, batches "
                             f"of {cfg.batch_size} each (global batch {self.dist.world_size * cfg.batch_size})")
            self.agent.enable_distributed(self.dist)  # rank 0's weights everywhere

    # -- checkpoints -----------------------------------------------------------------------------------------
    def _state(self, step: int) -> dict:
        return {"step": step, "num_updates": step, "episodes": 0, "evals": self.evals,
                "elapsed": self.elapsed_before + time.time() - self._t0,
                # the episodes of an evaluation that a stop cut short, which the resumed run continues after
                "eval_progress": self.eval_progress}

    def _save(self, step: int, *also: str) -> None:
        """models/checkpoint.pt (for resume; the one before is kept as checkpoint.prev.pt), and the same checkpoint
        under the names ``also``. Refused when an update since the last check was non-finite."""
        self._check_updates(step)
        if self.rank != 0:  # rank 0 writes the run's checkpoints
            return
        state = ckpt_io.make_checkpoint(self.agent, self._state(step))
        ckpt_io.save_rotating(state, self.ckpt_path)
        for path in (self.run_dir / "models" / name for name in also):
            ckpt_io.atomic_save(state, path)

    def _check_updates(self, step: int) -> None:
        bad = self.agent.nonfinite_updates()
        if bad:
            last = f"; the last good checkpoint is {self.ckpt_path}" if self.ckpt_path.is_file() else ""
            raise NonFiniteError(f"{self.cfg.task}: non-finite {', '.join(bad)} in an update before update "
                                 f"{step:,}; the run stops without saving{last}. Lower lr or check the dataset")

    def _restore(self) -> list[str]:
        ckpt, _, notes = ckpt_io.load_latest(self.ckpt_path)
        ckpt_io.check_compatible(ckpt, self.cfg, self.agent.model)
        changes = ckpt_io.changed_settings(ckpt.get("config") or {}, self.cfg)
        if changes:
            notes.append("note: settings changed since the checkpoint: " + "; ".join(changes))
        self.agent.load_state_dict(ckpt["agent"])
        t = ckpt["trainer"]
        self.step, self.evals, self.elapsed_before = t["step"], list(t["evals"]), t["elapsed"]
        self.eval_progress = t.get("eval_progress")
        ckpt_io.set_rng_state(ckpt["rng"])
        # The dataset is reloaded from data_dir; only the sampling stream continues from a fresh seed per resume.
        self.buffer.rng = np.random.default_rng([self.cfg.seed, self.step] + ([self.rank] if self.rank else []))
        if self.rank != 0:  # rank 0's RNG state was loaded: this rank's own (dropout masks, policy noise)
            torch.manual_seed(distributed.rank_seed(self.cfg.seed, self.rank) + self.step)
        return notes

    # -- logging ---------------------------------------------------------------------------------------------
    def _log(self, name: str, row: dict, step: int) -> None:
        if name in self.csv:
            self.csv[name].append(row)
        self.logger.log("pretrain" if name == "eval" else name, row, step)

    def _eval_due(self, step: int) -> bool:
        """Whether the model after ``step`` updates is due an evaluation: a multiple of ``eval_freq`` (0 included)
        that has none recorded yet (a resumed run has the evaluations its checkpoint holds)."""
        return step % self.cfg.eval_freq == 0 and not any(e["iteration"] == step for e in self.evals)

    def _eval(self, step: int) -> bool:
        """Evaluate and log; False when a stop cut it short (not recorded: it runs again on resume).
        Data-parallel: rank 0 evaluates, the others wait for its result and record it too."""
        if self.dist is None:
            return self._evaluate(step, self.stop)
        return self.dist.evaluate_on_main(lambda stop: self._evaluate(step, stop), self.evals, self.stop)

    def _evaluate(self, step: int, stop: StopRequest) -> bool:
        """:meth:`_eval` in this process. A stop drops the episodes in progress and keeps those finished
        (``eval_progress``, in the checkpoint written next) with the random states after them: the resumed run
        continues the evaluation there, with the results an uninterrupted one would have (an evaluation of many
        tasks x 10 episodes is hours on a CPU)."""
        if self.cfg.eval_episodes == 0:
            return True
        video: list | None = [] if self.cfg.save_video else None  # the first episode of the first task
        progress = self.eval_progress
        finished = dict(progress["tasks"]) if progress and progress["iteration"] == step else {}
        rng = ckpt_io.rng_state()

        def on_episodes(so_far: dict) -> None:
            nonlocal finished, rng
            finished, rng = so_far, ckpt_io.rng_state()

        out = evaluate_tasks(self.agent, self.env, self.cfg.eval_episodes, tasks=self.eval_ids,
                             seed=eval_seed(self.cfg.seed, step), video=video, stop=stop, abandon=True,
                             finished=finished, on_episodes=on_episodes)
        if out["stopped"]:
            ckpt_io.set_rng_state(rng)
            self.eval_progress = {"iteration": step, "tasks": finished} if any(finished.values()) else None
            return False
        self.eval_progress = None
        row: dict = {"iteration": step, "normalized_score": out["normalized_score"]}
        for name, r in out["tasks"].items():
            row[f"episode_reward+{name}"] = r["episode_reward"]
            row[f"episode_success+{name}"] = r["episode_success"]
        row["elapsed_time"] = self.elapsed_before + time.time() - self._t0
        self.evals.append({"iteration": step, "normalized_score": out["normalized_score"],
                           "tasks": {n: normalized_score(n, r) for n, r in out["tasks"].items()}})
        self._log("eval", row, step)
        self.logger.info(f"eval | iteration {step:,} | normalized score {out['normalized_score']:.2f} over "
                         f"{len(out['tasks'])} tasks | {row['elapsed_time']:.0f} s")
        if video:
            from .video import save_video

            first = next(iter(out["tasks"]))
            path = save_video(video, self.run_dir / "videos" / f"eval_{step}_{first}.mp4")
            self.logger.log_video(video, path, step)
        return True

    # -- loop ------------------------------------------------------------------------------------------------
    def train(self) -> TrainResult:
        """Train to ``steps`` updates (or until a stop); the run folder is given up when it returns (and taken
        again by a later call)."""
        if self._lock is not None:
            self._lock.acquire()
        try:
            return self._train()
        finally:
            self._release()

    def _train(self) -> TrainResult:
        cfg, agent, stop = self.cfg, self.agent, self.stop
        self._t0 = time.time()
        metrics = MetricSums()
        log_every = min(cfg.eval_freq, 1000)
        step = self.step
        forced = False
        try:
            with stop.handle_signals():
                while step < cfg.steps and not stop.agree():  # data-parallel: the ranks agree here
                    if self._eval_due(step):
                        if not self._eval(step):
                            break  # stopped during the evaluation: it runs again on resume
                        if step > 0 and cfg.save_agent:
                            self._save(step, f"{step}.pt")
                    metrics.append(agent.update(self.buffer.sample()))
                    step += 1
                    if step % log_every == 0:
                        row = {"iteration": step, **_metric_means(metrics),
                               "elapsed_time": self.elapsed_before + time.time() - self._t0}
                        metrics.clear()
                        self._check_updates(step)
                        self._log("train", row, step)
                    self.logger.progress(step)
                # The final model is evaluated too (the reference's loop stops before it): a stop during this
                # evaluation saves below, and the evaluation runs again on resume.
                if not stop and step >= cfg.steps and self._eval_due(step):
                    self._eval(step)
                if stop:
                    # A safe point: the update or evaluation episode in progress has completed.
                    if cfg.save_agent:
                        self._save(step)
                    saved = f"checkpoint {self.ckpt_path} written; " if cfg.save_agent else ""
                    self.logger.info(f"stopped ({stop.reason}) at update {step:,}; {saved}rerun the same command "
                                     "with resume=true to continue")
        except BaseException as e:
            # A second signal stops at once (KeyboardInterrupt, or what it surfaced as inside compiled code).
            if not (isinstance(e, KeyboardInterrupt) or stop.forced):
                self.logger.close()
                raise
            forced = True
            self.logger.info(f"\nstopped at once at update {step:,}; nothing saved now: rerun the same command with "
                             "resume=true to continue from the last checkpoint")
        interrupted = bool(stop) or forced
        if not interrupted and cfg.save_agent:
            self._save(step, "final.pt")
        self.env.close()
        self.logger.close()
        if self.rank == 0:
            (self.run_dir / "evals.json").write_text(json.dumps(self.evals, indent=1))
        return TrainResult(agent, step, step, 0, self.evals, self.run_dir, interrupted, forced)
