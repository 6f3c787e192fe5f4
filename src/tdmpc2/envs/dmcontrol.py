"""DeepMind Control Suite adapter (spec §4.2): flattened float32 observations, actions in [-1, 1], action repeat 2,
500 agent steps per episode, seeded through the task's random state; optional 64x64 RGB with 3 stacked frames."""

from __future__ import annotations

import os
from collections import deque
from typing import TYPE_CHECKING, Any

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; glfw (the default) fails without a display

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit

from .spec import EnvSpec
from .wrappers import ActionRepeat

if TYPE_CHECKING:
    from ..config import Config

ACTION_REPEAT = 2
EPISODE_LENGTH = 500  # agent steps (= DMC's 1000 control steps under action repeat 2)
DOMAIN_ALIASES = {"cup": "ball_in_cup", "pointmass": "point_mass"}


def _split(task: str) -> tuple[str, str]:
    name = task.removeprefix("dmc/").replace("-", "_")
    domain, _, rest = name.partition("_")
    if not rest:
        raise ValueError(f"DMControl task names look like <domain>-<task>, got {task!r}")
    return DOMAIN_ALIASES.get(domain, domain), rest


def load_dm_env(task: str, seed: int):
    """The raw dm_control environment of a task name (custom TD-MPC2 tasks included)."""
    from dm_control import suite

    from . import dmc_tasks

    name = task.removeprefix("dmc/")
    if name in dmc_tasks.TASKS:
        return dmc_tasks.load(name, seed)
    domain, sub = _split(name)
    if (domain, sub) not in suite.ALL_TASKS:
        from .registry import UnknownTaskError

        raise UnknownTaskError(f"dm_control has no task {domain}/{sub} (from {task!r})")
    return suite.load(domain, sub, task_kwargs={"random": seed}, visualize_reward=False)


def set_fast_rendering(model) -> None:
    """Turn off MSAA, shadows and reflections of a MuJoCo model's renders (``render=fast``).

    dm_control renders with the model's own visual settings (4x MSAA, light shadows, the floor's reflectance), which
    is what the reference's pixel observations look like; on a CPU renderer (OSMesa, or EGL on llvmpipe) those
    effects cost most of the frame. Frames keep their content but lose the effects, so an agent trained on them
    sees other images than the published pixel results were learned on.
    """
    model.vis.quality.offsamples = 0
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


class DMControlEnv(gym.Env):
    """One dm_control task as a Gymnasium env (one control step per ``step``).

    ``terminated`` is true only when dm_control ends an episode with discount 0; its time limit is a truncation.
    ``render``: "reference" renders as dm_control does by default (``physics.render``, the reference's pixels);
    "fast" without MSAA, shadows and reflections (:func:`set_fast_rendering`), for observations and videos alike.
    """

    def __init__(self, task: str, seed: int, render_size: int = 384, render: str = "reference") -> None:
        self.metadata = {"render_modes": ["rgb_array"]}  # an instance variable of gym.Env
        self.task = task
        self._env = load_dm_env(task, seed)
        if render == "fast":
            set_fast_rendering(self._env.physics.model)
        elif render != "reference":
            raise ValueError(f"render={render!r}: choose reference or fast")
        spec = self._env.action_spec()
        self._low = spec.minimum.astype(np.float64)
        self._high = spec.maximum.astype(np.float64)
        self._action_dtype = spec.dtype
        dim = sum(int(np.prod(v.shape)) for v in self._env.observation_spec().values())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, spec.shape, np.float32)
        self.render_mode = "rgb_array"
        self.render_size = render_size
        self.camera_id = 2 if task.removeprefix("dmc/").startswith("quadruped") else 0

    @property
    def physics(self):
        return self._env.physics

    def _obs(self, ts) -> np.ndarray:
        return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in ts.observation.values()])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            # dm_control draws initial states from the task's RandomState; reseeding it makes reset(seed) exact.
            self._env.task._random = np.random.RandomState(seed)
        ts = self._env.reset()
        return self._obs(ts), {"success": 0.0}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        a = (self._low + (a + 1.0) * 0.5 * (self._high - self._low)).astype(self._action_dtype)
        ts = self._env.step(a)
        last = ts.last()
        terminated = bool(last and ts.discount == 0.0)
        return self._obs(ts), float(ts.reward or 0.0), terminated, bool(last and not terminated), {"success": 0.0}

    # gymnasium annotates render() as returning an unbound TypeVar, which no concrete override can match.
    def render(self, size: int | None = None) -> np.ndarray:  # type: ignore[override]
        size = size or self.render_size
        return self.physics.render(size, size, camera_id=self.camera_id)


class PixelObs(gym.Wrapper):
    """Replace observations by the last ``frames`` RGB renders stacked channel-first: (3 * frames, size, size)
    uint8. At reset the first frame is repeated (spec §4.2). Frames are ``physics.render(size, size, camera_id)``
    with the settings the env was built with (``render=reference`` or ``fast``, see :class:`DMControlEnv`)."""

    def __init__(self, env: gym.Env, size: int = 64, frames: int = 3) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, DMControlEnv):
            raise TypeError(f"PixelObs renders DMControl envs, got {type(base).__name__}")
        self._base = base
        self.size, self.frames = size, frames
        self._stack: deque[np.ndarray] = deque(maxlen=frames)
        self.observation_space = gym.spaces.Box(0, 255, (3 * frames, size, size), np.uint8)

    def _frame(self) -> np.ndarray:
        return np.ascontiguousarray(self._base.render(self.size).transpose(2, 0, 1))

    def reset(self, **kwargs):
        _, info = self.env.reset(**kwargs)
        frame = self._frame()
        for _ in range(self.frames):
            self._stack.append(frame)
        return np.concatenate(self._stack), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        self._stack.append(self._frame())
        return np.concatenate(self._stack), reward, terminated, truncated, info


def make(task: str, cfg: Config) -> tuple[gym.Env, EnvSpec]:
    """Build a DMControl task with the reference settings (action repeat 2, 500 agent steps)."""
    env: gym.Env = DMControlEnv(task, cfg.seed, render=cfg.render)
    env = ActionRepeat(env, ACTION_REPEAT)
    if cfg.obs == "rgb":
        env = PixelObs(env)
    env = TimeLimit(env, max_episode_steps=EPISODE_LENGTH)
    return env, EnvSpec.of(
        env, task, "dmcontrol", EPISODE_LENGTH,
        action_repeat=ACTION_REPEAT, can_terminate=False, has_success=False,
    )
