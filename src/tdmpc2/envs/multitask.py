"""Multitask task sets (mt30, mt80 and sets of your own, ``set:...``) as one Gymnasium env (spec §4.7, §5).

One single-task env per task of the set, built on first use (mt80 holds 80 simulators; an evaluation of a few tasks
should not pay for all of them). The per-task facts (observation and action dims, episode length) of DMControl and
Meta-World tasks are static (:func:`tdmpc2.tasks.static_task_facts`); those of other tasks in a set of your own
(``gym/<id>``, MyoSuite, ...) are read from their envs (:func:`set_facts`), which are then kept for use.

Observations are zero-padded at the end to the set's largest observation, the agent's actions have the set's
largest action dimension and only the task's first ``A_task`` entries reach the task (the agent masks the rest,
spec §2.10). The task is chosen at reset: ``reset(options={"task": i})`` with the task's
id (its index in the set, as in the datasets and checkpoints) or its name; without the option the current task is
kept. (The reference's ``reset(task_idx=-1)`` defaults to the last task instead.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from .. import tasks as T
from .spec import EnvSpec

if TYPE_CHECKING:
    from ..config import Config

MakeTask = Callable[[str], tuple[gym.Env, EnvSpec]]


class MultitaskEnv(gym.Env):
    """The tasks of a set behind one env. ``task_id`` is the task of the current episode (in ``info["task"]`` too).

    Args:
        tasks: task names in id order. make: builds one task's env and spec, ``make(name) -> (env, EnvSpec)``.
        obs_dim: the set's padded observation dimension. action_dims: each task's action dimension.
        action_dim: the padded action dimension (default: the largest of action_dims).
        built: envs already built (by id), e.g. those :func:`set_facts` built to read their dims.
    """

    def __init__(self, tasks: tuple[str, ...], make: MakeTask, obs_dim: int, action_dims: tuple[int, ...],
                 action_dim: int | None = None, built: dict[int, tuple[gym.Env, EnvSpec]] | None = None) -> None:
        self.metadata = {"render_modes": ["rgb_array"]}  # an instance variable of gym.Env
        self.tasks = tuple(tasks)
        self.action_dims = tuple(action_dims)
        self._make = make
        self._envs: dict[int, gym.Env] = {i: env for i, (env, _) in (built or {}).items()}
        self._specs: dict[int, EnvSpec] = {i: spec for i, (_, spec) in (built or {}).items()}
        self.task_id = 0
        self.obs_dim = obs_dim
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(action_dim or max(action_dims),), dtype=np.float32)

    def task_index(self, task: int | str) -> int:
        """Task id of a name or id of this set; a clear error for anything else."""
        return T.task_index(self.tasks, task)

    def env(self, task: int | str) -> gym.Env:
        """The single-task env of a task (built on first use)."""
        i = self.task_index(task)
        if i not in self._envs:
            env, spec = self._make(self.tasks[i])
            if spec.obs_shape[0] > self.obs_dim or spec.action_dim != self.action_dims[i]:
                raise RuntimeError(f"{self.tasks[i]}: obs {spec.obs_shape}, action dim {spec.action_dim} do not fit "
                                   f"the set's padded obs dim {self.obs_dim} / action dim {self.action_dims[i]}")
            self._envs[i], self._specs[i] = env, spec
        return self._envs[i]

    def spec_of(self, task: int | str) -> EnvSpec:
        """The single-task spec of a task (its episode length, action repeat, ...)."""
        i = self.task_index(task)
        self.env(i)
        return self._specs[i]

    def pad(self, obs: np.ndarray) -> np.ndarray:
        """A task's observation zero-padded to the set's size."""
        out = np.zeros(self.obs_dim, dtype=np.float32)
        out[: obs.shape[0]] = obs
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if options and "task" in options:
            self.task_id = self.task_index(options["task"])
        obs, info = self.env(self.task_id).reset(seed=seed)
        info["task"] = self.task_id
        return self.pad(obs), info

    def step(self, action):
        a = np.asarray(action, dtype=np.float32)[: self.action_dims[self.task_id]]
        obs, reward, terminated, truncated, info = self._envs[self.task_id].step(a)
        info["task"] = self.task_id
        return self.pad(obs), reward, terminated, truncated, info

    def render(self):
        return self.env(self.task_id).unwrapped.render()

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


@dataclass(frozen=True)
class SetFacts:
    """Per-task facts of a task set, in task-id order (obs_dims[i] is task i's), and the padded sizes."""

    tasks: tuple[str, ...]
    obs_dims: tuple[int, ...]
    action_dims: tuple[int, ...]
    episode_lengths: tuple[int, ...]  # agent steps (after action repeat): decide the per-task discounts
    action_repeats: tuple[int, ...]
    has_success: tuple[bool, ...]
    can_terminate: tuple[bool, ...]

    @property
    def obs_dim(self) -> int:
        """The padded observation size: the largest of the set."""
        return max(self.obs_dims)

    @property
    def action_dim(self) -> int:
        """The padded action size: the largest of the set."""
        return max(self.action_dims)


def _single_cfg(cfg: Config, task: str) -> Config:
    """A single-task copy of a set's config for one of its sub-envs (same seed and settings)."""
    return cfg.replace(task=task, finetune=None, finetune_set=None, finetune_task=None)


def set_facts(name: str, cfg: Config, keep: dict[int, tuple[gym.Env, EnvSpec]] | None = None) -> SetFacts:
    """Facts of a task set (``mt30``, ``mt80``, ``set:...``): static for DMControl and Meta-World tasks, read from
    the task's env for any other (built with ``cfg``'s seed and settings). Built envs are put into ``keep`` (by
    task id) when it is given, else closed.

    Raises ConfigError for a task whose observations are not a state vector (task sets pad state vectors).
    """
    from .registry import make_single

    tasks = T.set_tasks(name)
    obs, act, length, repeat, success, term = [], [], [], [], [], []
    for i, task in enumerate(tasks):
        static = T.static_task_facts(task)
        if static is not None:
            obs.append(static[0])
            act.append(static[1])
            length.append(static[2])
            # DMControl and Meta-World both repeat each action twice (spec §4.2, §4.3)
            repeat.append(2)
            success.append(task.startswith("mw-"))
            term.append(False)
            continue
        env, spec = make_single(task, _single_cfg(cfg, task))
        if len(spec.obs_shape) != 1:
            from ..config import ConfigError

            env.close()
            raise ConfigError(f"task {task} (id {i} of {T.set_label(name)}) has observations of shape "
                             f"{spec.obs_shape}: task sets pad state vectors, so every task needs obs=state")
        obs.append(spec.obs_shape[0])
        act.append(spec.action_dim)
        length.append(spec.episode_length)
        repeat.append(spec.action_repeat)
        success.append(spec.has_success)
        term.append(spec.can_terminate)
        if keep is not None:
            keep[i] = (env, spec)
        else:
            env.close()
    return SetFacts(tuple(tasks), tuple(obs), tuple(act), tuple(length), tuple(repeat), tuple(success), tuple(term))


def make_multitask(name: str, cfg: Config) -> tuple[MultitaskEnv, EnvSpec]:
    """The env and spec of a task set (``mt30``, ``mt80``, ``set:...``). Sub-envs are built with the same seed and
    settings, on first use (those whose facts had to be read from the env are built already)."""
    from .registry import make_single

    if cfg.obs != "state":
        raise ValueError(f"{T.set_label(name)} is a task set, which is state-based: obs={cfg.obs} is not supported")
    built: dict[int, tuple[gym.Env, EnvSpec]] = {}
    facts = set_facts(name, cfg, keep=built)

    def make(task: str) -> tuple[gym.Env, EnvSpec]:
        return make_single(task, _single_cfg(cfg, task))

    env = MultitaskEnv(facts.tasks, make, facts.obs_dim, facts.action_dims, built=built)
    spec = EnvSpec(
        task=name, domain="multitask", obs_shape=(facts.obs_dim,), action_dim=facts.action_dim,
        # the longest episode of the set (500: the DMC tasks); per-task lengths give the per-task discounts
        episode_length=max(facts.episode_lengths), action_repeat=max(facts.action_repeats),
        # a set with a task that can terminate gets the termination head by default (episodic=none)
        can_terminate=any(facts.can_terminate), has_success=any(facts.has_success), tasks=facts.tasks,
        action_dims=facts.action_dims, episode_lengths=facts.episode_lengths,
    )
    return env, spec


def make_finetune_env(task: str, set_name: str, cfg: Config) -> tuple[MultitaskEnv, EnvSpec]:
    """One task presented like a task of ``set_name`` (observations padded to the set's size, the set's action
    dimension), for finetuning a model trained on that set (``finetune=PATH``). Its task id is 0."""
    from ..config import ConfigError
    from .registry import make_single

    label = T.set_label(set_name)
    if cfg.obs != "state":
        raise ConfigError(f"finetuning from {label} needs state observations (the set is state-based), not "
                          f"obs={cfg.obs}")
    facts = set_facts(set_name, cfg)
    inner, spec = make_single(task, cfg)
    obs_dim, action_dim = facts.obs_dim, facts.action_dim
    if len(spec.obs_shape) != 1 or spec.obs_shape[0] > obs_dim or spec.action_dim > action_dim:
        inner.close()
        raise ConfigError(f"{task} (obs {spec.obs_shape}, {spec.action_dim} actions) does not fit a model trained on "
                          f"{label} (obs padded to {obs_dim}, {action_dim} actions): it cannot be finetuned from it")
    env = MultitaskEnv((task,), lambda _name: (inner, spec), obs_dim, (spec.action_dim,), action_dim=action_dim)
    env.env(0)
    return env, EnvSpec(
        task=task, domain=spec.domain, obs_shape=(obs_dim,), action_dim=action_dim,
        episode_length=spec.episode_length, action_repeat=spec.action_repeat, can_terminate=spec.can_terminate,
        has_success=spec.has_success, tasks=(task,), action_dims=(spec.action_dim,),
        episode_lengths=(spec.episode_length,),
    )
