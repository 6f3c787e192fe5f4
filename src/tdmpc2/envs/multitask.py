"""Multitask task sets (mt30, mt80) as one Gymnasium env (spec §4.7, §5).

One single-task env per task of the set, built on first use (mt80 holds 80 simulators; an evaluation of a few tasks
should not pay for all of them). Observations are zero-padded at the end to the set's largest observation, the
agent's actions have the set's largest action dimension and only the task's first ``A_task`` entries reach the task
(the agent masks the rest, spec §2.10). The task is chosen at reset: ``reset(options={"task": i})`` with the task's
id (its index in the set, as in the datasets and checkpoints) or its name; without the option the current task is
kept. (The reference's ``reset(task_idx=-1)`` defaults to the last task instead.)
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from .. import tasks as T
from .spec import EnvSpec


class MultitaskEnv(gym.Env):
    """The tasks of a set behind one env. ``task_id`` is the task of the current episode (in ``info["task"]`` too).

    Args:
        tasks: task names in id order. make: builds one task's env and spec, ``make(name) -> (env, EnvSpec)``.
        obs_dim: the set's padded observation dimension. action_dims: each task's action dimension.
        action_dim: the padded action dimension (default: the largest of action_dims).
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"]}

    def __init__(self, tasks: tuple[str, ...], make, obs_dim: int, action_dims: tuple[int, ...],
                 action_dim: int | None = None) -> None:
        self.tasks = tuple(tasks)
        self.action_dims = tuple(action_dims)
        self._make = make
        self._envs: dict[int, gym.Env] = {}
        self._specs: dict[int, EnvSpec] = {}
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


def make_multitask(name: str, cfg) -> tuple[MultitaskEnv, EnvSpec]:
    """The env and spec of a task set (``mt30``, ``mt80``). Sub-envs are built with the same seed and settings."""
    from .registry import make_single

    if cfg.obs != "state":
        raise ValueError(f"{name} is state-based: obs={cfg.obs} is not supported for task sets")
    facts = T.task_set_facts(name)
    single = cfg.replace(task=facts["tasks"][0])  # a single-task copy (the sub-envs' own settings)

    def make(task: str):
        return make_single(task, single.replace(task=task))

    env = MultitaskEnv(tuple(facts["tasks"]), make, facts["obs_dim"], tuple(facts["action_dims"]))
    has_success = any(t.startswith("mw-") for t in facts["tasks"])
    spec = EnvSpec(
        task=name, domain="multitask", obs_shape=(facts["obs_dim"],), action_dim=facts["action_dim"],
        # the longest episode of the set (500: the DMC tasks); per-task lengths give the per-task discounts
        episode_length=max(facts["episode_lengths"]), action_repeat=2, can_terminate=False,
        has_success=has_success, tasks=tuple(facts["tasks"]), action_dims=tuple(facts["action_dims"]),
        episode_lengths=tuple(facts["episode_lengths"]),
    )
    return env, spec


def make_finetune_env(task: str, set_name: str, cfg) -> tuple[MultitaskEnv, EnvSpec]:
    """One task presented like a task of ``set_name`` (observations padded to the set's size, the set's action
    dimension), for finetuning a model trained on that set (``finetune=PATH``). Its task id is 0."""
    from ..config import ConfigError
    from .registry import make_single

    facts = T.task_set_facts(set_name)
    if cfg.obs != "state":
        raise ConfigError(f"finetuning from {set_name} needs state observations (the set is state-based), not "
                         f"obs={cfg.obs}")
    inner, spec = make_single(task, cfg)
    obs_dim, action_dim = facts["obs_dim"], facts["action_dim"]
    if len(spec.obs_shape) != 1 or spec.obs_shape[0] > obs_dim or spec.action_dim > action_dim:
        inner.close()
        raise ConfigError(f"{task} (obs {spec.obs_shape}, {spec.action_dim} actions) does not fit a model trained on "
                         f"{set_name} (obs padded to {obs_dim}, {action_dim} actions): it cannot be finetuned from it")
    env = MultitaskEnv((task,), lambda _name: (inner, spec), obs_dim, (spec.action_dim,), action_dim=action_dim)
    env.env(0)
    return env, EnvSpec(
        task=task, domain=spec.domain, obs_shape=(obs_dim,), action_dim=action_dim,
        episode_length=spec.episode_length, action_repeat=spec.action_repeat, can_terminate=spec.can_terminate,
        has_success=spec.has_success, tasks=(task,), action_dims=(spec.action_dim,),
        episode_lengths=(spec.episode_length,),
    )
