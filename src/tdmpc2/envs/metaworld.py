"""Meta-World adapter (spec §4.3): the 50 goal-observable tasks ``mw-<name>`` of metaworld 3.0.0.

The paper used Meta-World v2 (``<name>-v2-goal-observable``, mujoco-py). metaworld 3.0.0 only ships v3 (same
task set and observation layout, ported to the ``mujoco`` bindings; some reward functions were fixed), so
``mw-<name>`` maps to ``<name>-v3-goal-observable``. Settings follow the reference: a new random goal and
object placement every episode, one extra zero-action step after each reset, action repeat 2, 100 agent steps
per episode, and ``info["success"]`` = Meta-World's success flag at the final simulator step. Observations are
39-D, actions 4-D.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; glfw (the default) fails without a display

from typing import TYPE_CHECKING, Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.wrappers import TimeLimit
from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
from metaworld.sawyer_xyz_env import SawyerMocapBase

from .gymnasium import MujocoRenderWrapper, require_state_obs
from .spec import EnvSpec, space_shape
from .wrappers import ActionRepeat, Float32Obs, NormalizeActions, SuccessInfo

if TYPE_CHECKING:
    from ..config import Config

ACTION_REPEAT = 2
EPISODE_LENGTH = 100  # agent steps (200 simulator steps; Meta-World's own limit of 500 is never reached)
RENDER_SIZE = 384
RENDER_CAMERA = "corner2"
# The reference moves corner2 here; metaworld 3.1.1 ships the same view as a new camera "corner4".
RENDER_CAMERA_POS = (0.75, 0.075, 0.7)

# Weld constraint data metaworld writes for its mocap (the first 11 of MuJoCo's weld parameters).
_WELD_DATA = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0])


def _reset_mocap_welds(self: SawyerMocapBase) -> None:
    """Replacement for ``SawyerMocapBase.reset_mocap_welds`` that works on mujoco >= 4.

    metaworld assigns an 11-element array to each weld row of ``model.eq_data``; mujoco 4 has 12 entries per
    row (``mjNEQDATA`` = 12), so the original raises ``ValueError: could not broadcast input array from shape
    (11,) into shape (12,)`` on the first reset. Writing only the first 11 entries gives the same constraint
    and leaves the 12th at mujoco's default (1.0), on any mujoco version.
    """
    if self.model.nmocap > 0 and self.model.eq_data is not None:
        for i in range(self.model.eq_data.shape[0]):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i, : _WELD_DATA.size] = _WELD_DATA


def apply_mujoco4_patch() -> None:
    """Install :func:`_reset_mocap_welds` on metaworld's base class (idempotent; done at import time)."""
    if SawyerMocapBase.reset_mocap_welds is not _reset_mocap_welds:
        cls: Any = SawyerMocapBase  # replacing a method of a typed class: done through an untyped alias
        cls._tdmpc2_original_reset_mocap_welds = SawyerMocapBase.reset_mocap_welds
        cls.reset_mocap_welds = _reset_mocap_welds


apply_mujoco4_patch()


def env_name(task: str) -> str:
    """Meta-World v3 environment name of a task: ``mw-reach`` -> ``reach-v3-goal-observable``."""
    return f"{task.removeprefix('mw-')}-v3-goal-observable"


class MetaWorldEnv(MujocoRenderWrapper):
    """One goal-observable Meta-World v3 task with the reference's reset and seeding (one simulator step per
    ``step``; action repeat and time limit are added by :func:`make`).

    Seeding: metaworld draws goals from ``env.np_random`` only when ``seeded_rand_vec`` is set (otherwise from
    the global ``np.random``, so runs would not be reproducible), and ``reset(seed=...)`` is ignored by
    metaworld, so a seed passed to :meth:`reset` is forwarded to ``env.seed``.
    """

    def __init__(self, task: str, seed: int, render_size: int = RENDER_SIZE) -> None:
        name = env_name(task)
        if name not in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
            from .registry import UnknownTaskError

            raise UnknownTaskError(f"metaworld has no environment {name!r} (from task {task!r})")
        # metaworld types the dict's values as type[SawyerXYZEnv], but the goal-observable classes it builds
        # replace __init__ with one that takes the seed.
        env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[name](seed=seed)  # type: ignore[call-arg]
        env._freeze_rand_vec = False  # new goal and object positions at every reset (the constructor froze)
        env.seeded_rand_vec = True
        env.seed(seed)
        super().__init__(env)
        self._mw = env  # the metaworld env itself (self.env is typed as a plain gym.Env)
        self.task = task
        self.render_size = render_size
        model = env.model
        model.cam_pos[model.camera(RENDER_CAMERA).id] = RENDER_CAMERA_POS
        self._zero_action = np.zeros(space_shape(env.action_space), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._mw.seed(seed)
        obs, info = self.env.reset()
        # The reference steps once with a zero action after every reset and discards the result, so the first
        # observation an agent sees is one simulator step old. Kept for fidelity (it only shifts the start).
        self.env.step(self._zero_action)
        info = dict(info)
        info["success"] = 0.0
        return obs, info

    # gymnasium annotates render() as returning an unbound TypeVar, which no concrete override can match.
    def render(self, size: int | None = None) -> np.ndarray:  # type: ignore[override]
        """RGB frame (size x size x 3, uint8) from the moved corner2 camera.

        Uses ``mujoco.Renderer`` without shadows and reflections (about 4x faster on a CPU renderer than
        metaworld's own renderer). The camera is mounted upside down, so the frame is flipped vertically,
        which is also what the reference's mujoco-py renderer returned.
        """
        frame = self._frame(self._mw.model, self._mw.data, size or self.render_size, RENDER_CAMERA)
        return np.ascontiguousarray(frame[::-1])


def make(task: str, cfg: Config) -> tuple[gym.Env, EnvSpec]:
    """Build a Meta-World task with the reference settings (action repeat 2, 100 agent steps, success at the
    final step). State observations only: ``obs=rgb`` is a ValueError."""
    require_state_obs(cfg, task, "Meta-World")
    env: gym.Env = MetaWorldEnv(task, cfg.seed)
    env = NormalizeActions(env)  # already [-1, 1]; keeps the clipping and dtype handling of every domain
    env = ActionRepeat(env, ACTION_REPEAT)
    env = SuccessInfo(env)
    env = Float32Obs(env)
    env = TimeLimit(env, max_episode_steps=EPISODE_LENGTH)
    return env, EnvSpec.of(
        env, task, "metaworld", EPISODE_LENGTH,
        action_repeat=ACTION_REPEAT, can_terminate=False, has_success=True,
    )
