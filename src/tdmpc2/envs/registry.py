"""Task registry: task name -> domain adapter, with lazy imports and clear errors.

Each domain lives in its own module exposing ``make(task: str, cfg: Config) -> tuple[gym.Env, EnvSpec]``. The
returned env follows the Gymnasium API (``terminated`` and ``truncated`` apart), takes actions in [-1, 1]^A,
returns float32 state (or uint8 pixel) observations, has ``info["success"]`` on every step, and already applies
the domain's action repeat and time limit (in agent steps).
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gymnasium as gym

from .. import tasks as T
from .spec import EnvSpec

if TYPE_CHECKING:
    from ..config import Config


class UnknownTaskError(ValueError):
    """A task name that no domain knows; the message lists close matches."""


class MissingExtraError(ImportError):
    """A task whose simulator package is not installed; the message names the pip extra."""


@dataclass(frozen=True)
class Domain:
    """A family of tasks served by one adapter module."""

    name: str
    module: str  # adapter module exposing make(task, cfg)
    tasks: tuple[str, ...] = ()  # static task names (checked and suggested without importing anything)
    prefix: str | None = None  # dynamic names: any task starting with this prefix (e.g. "gym/")
    extra: str | None = None  # pip extra that installs the simulator
    requires: tuple[str, ...] = ()  # top-level packages the adapter imports

    def matches(self, task: str) -> bool:
        return task in self.tasks or (self.prefix is not None and task.startswith(self.prefix))


DOMAINS: list[Domain] = [
    Domain("dmcontrol", "tdmpc2.envs.dmcontrol", T.DMC_TASKS, prefix="dmc/", requires=("dm_control",)),
    Domain("metaworld", "tdmpc2.envs.metaworld", T.METAWORLD_TASKS, extra="metaworld", requires=("metaworld",)),
    Domain("myosuite", "tdmpc2.envs.myosuite", T.MYOSUITE_TASKS, extra="myosuite", requires=("myosuite",)),
    Domain("maniskill", "tdmpc2.envs.maniskill", T.MANISKILL_TASKS, prefix="maniskill/", extra="maniskill",
           requires=("mani_skill",)),
    Domain("gym", "tdmpc2.envs.gymnasium", prefix="gym/", extra="gym", requires=("gymnasium",)),
]

# User-registered factories: name -> (factory returning a gym.Env, max_episode_steps or None); see register().
CUSTOM: dict[str, tuple[Callable[..., gym.Env], int | None]] = {}


def register(name: str, factory: Callable[..., gym.Env], *, max_episode_steps: int | None = None) -> None:
    """Register a user environment under ``name`` so that ``tdmpc2 train task=<name>`` trains on it.

    ``factory()`` (or ``factory(seed=...)`` if it accepts a ``seed`` keyword) must return a Gymnasium env with a
    Box action space; actions are rescaled from [-1, 1] to its bounds and episodes are limited to
    ``max_episode_steps`` (default: the env's own TimeLimit, else 1000).
    """
    CUSTOM[name] = (factory, max_episode_steps)


def all_task_names() -> list[str]:
    names = [t for d in DOMAINS for t in d.tasks]
    return names + list(T.TASK_SETS) + list(CUSTOM)


def find_domain(task: str) -> Domain:
    """Return the domain serving ``task`` or raise UnknownTaskError with suggestions."""
    if task in CUSTOM or ":" in task:
        return Domain("custom", "tdmpc2.envs.gymnasium", requires=("gymnasium",))
    for domain in DOMAINS:
        if domain.matches(task):
            return domain
    close = difflib.get_close_matches(task, all_task_names(), n=5, cutoff=0.6)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    raise UnknownTaskError(
        f"unknown task {task!r}.{hint} Tasks: the paper's 104 (e.g. cartpole-balance, mw-reach, myo-reach, "
        "pick-cube), mt30/mt80, any dm_control task as dmc/<domain>-<task>, any Gymnasium id as gym/<id> "
        "(e.g. gym/Hopper-v5), or a Python entry point module.path:factory."
    )


def import_adapter(domain: Domain):
    """Import the adapter module; a missing simulator package becomes MissingExtraError naming the extra."""
    for pkg in domain.requires:
        try:
            importlib.import_module(pkg)
        except ImportError as e:
            extra = domain.extra or domain.name
            raise MissingExtraError(
                f"{domain.name} tasks need the package {pkg!r}, which is not installed ({e}). "
                f"Install it with: pip install 'tdmpc2[{extra}]'"
            ) from e
    return importlib.import_module(domain.module)


def make_single(task: str, cfg: Config) -> tuple[gym.Env, EnvSpec]:
    domain = find_domain(task)
    return import_adapter(domain).make(task, cfg)
