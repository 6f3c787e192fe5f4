"""What the agent needs to know about an environment, returned by ``make_env`` instead of mutating the config."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym


@dataclass(frozen=True)
class EnvSpec:
    """Facts of a (possibly multitask) environment.

    Attributes:
        task: task name (e.g. ``cartpole-balance``, ``gym/Hopper-v5``, ``mt30``).
        domain: registry domain that built it (``dmcontrol``, ``metaworld``, ``gym`` ...).
        obs_shape: shape of one observation: (D,) for states, (9, 64, 64) for 3 stacked RGB frames.
        action_dim: action dimension; actions given to the env are in [-1, 1]^A.
        episode_length: maximum agent steps per episode (after action repeat); decides discount and seed steps.
        action_repeat: simulator steps per agent step; environment frames = agent steps * action_repeat.
        can_terminate: whether episodes can end by termination (not only by time limit).
        has_success: whether ``info["success"]`` is meaningful (Meta-World, ManiSkill, MyoSuite).
        tasks / action_dims / episode_lengths: per-task facts of a multitask set, or of the one task of a run that
            finetunes a multitask model (the agent is then task-conditioned); empty for plain single tasks.
    """

    task: str
    domain: str
    obs_shape: tuple[int, ...]
    action_dim: int
    episode_length: int
    action_repeat: int = 1
    can_terminate: bool = False
    has_success: bool = False
    tasks: tuple[str, ...] = field(default_factory=tuple)
    action_dims: tuple[int, ...] = field(default_factory=tuple)
    episode_lengths: tuple[int, ...] = field(default_factory=tuple)

    @property
    def multitask(self) -> bool:
        """Whether the agent is conditioned on a task id (a task set, or finetuning a multitask model)."""
        return len(self.tasks) > 0

    @classmethod
    def of(cls, env: gym.Env, task: str, domain: str, episode_length: int, **facts: Any) -> EnvSpec:
        """The spec of a single-task ``env`` as built (all wrappers applied): its observation shape and action
        dimension are read from its spaces, so they cannot drift from what the agent will be given; ``facts``
        are the other fields (``action_repeat``, ``can_terminate``, ``has_success``)."""
        return cls(task=task, domain=domain, obs_shape=space_shape(env.observation_space),
                   action_dim=space_shape(env.action_space)[0], episode_length=episode_length, **facts)


def space_shape(space: gym.Space[Any]) -> tuple[int, ...]:
    """The shape of an observation or action space (a Box: (D,), (C, H, W) or (A,)); an error for spaces without
    one (e.g. Dict), which the adapters flatten or refuse before they build an EnvSpec."""
    if space.shape is None:
        raise TypeError(f"expected a space with a shape (a Box), got {space}")
    return tuple(space.shape)
