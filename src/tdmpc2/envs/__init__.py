"""Environments: a registry of task domains behind one ``make_env`` (Gymnasium API)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import gymnasium as gym

from .registry import MissingExtraError, UnknownTaskError, find_domain, register
from .spec import EnvSpec

if TYPE_CHECKING:
    from ..config import Config

__all__ = ["EnvSpec", "MissingExtraError", "UnknownTaskError", "find_domain", "make_env", "register"]


def make_env(cfg: Config, task: str | None = None, seed: int | None = None) -> tuple[gym.Env, EnvSpec]:
    """Build the environment of ``cfg.task`` (or ``task``) seeded with ``cfg.seed`` (or ``seed``).

    Returns the env and its :class:`EnvSpec`. Raises UnknownTaskError (with suggestions) for unknown names and
    MissingExtraError (naming the pip extra) when the domain's simulator is not installed.
    """
    from .registry import make_single

    task = task or cfg.task
    if seed is not None and seed != cfg.seed:
        cfg = cfg.replace(seed=seed)
    from .. import tasks as T

    if T.is_task_set(task):  # mt30, mt80 or a set of your own (set:...)
        from .multitask import make_multitask

        return make_multitask(task, cfg)
    if cfg.finetune_set:
        from .multitask import make_finetune_env

        return make_finetune_env(task, cfg.finetune_set, cfg)
    return make_single(task, cfg)
