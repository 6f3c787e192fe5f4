"""MyoSuite adapter (spec §4.5): the paper's 10 musculoskeletal hand tasks on MyoSuite 3.0.0 (myo-sim 0.2.3).

Settings follow the reference: no action repeat, 100 agent steps per episode, the env's own ``terminated`` /
``truncated`` flags ignored (so episodes always run to the time limit and ``terminated`` is False), and
``info["success"]`` = MyoSuite's ``solved`` flag at the final step. Observation sizes are those of MyoSuite
3.0 (the paper's 2.x versions may differ); all tasks have 39 muscle actions.

MyoSuite 3 dropped ``env.sim`` (the reference's ``env.sim.renderer.render_offscreen``), so frames are rendered
with ``mujoco.Renderer`` on ``env.unwrapped.model`` / ``env.unwrapped.data``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; glfw (the default) fails without a display

import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import mujoco
import myosuite  # noqa: F401  (registers the myo* Gymnasium ids)
import numpy as np
from gymnasium.wrappers import TimeLimit

from .gymnasium import MujocoRenderWrapper, SeedOnFirstReset, require_state_obs
from .spec import EnvSpec
from .wrappers import Float32Obs, NormalizeActions, SuccessInfo

if TYPE_CHECKING:
    from ..config import Config

EPISODE_LENGTH = 100  # agent steps = simulator control steps (no action repeat)
RENDER_SIZE = 384
RENDER_CAMERA = "hand_side_inter"

TASKS: dict[str, str] = {
    "myo-reach": "myoHandReachFixed-v0",
    "myo-reach-hard": "myoHandReachRandom-v0",
    "myo-pose": "myoHandPoseFixed-v0",
    "myo-pose-hard": "myoHandPoseRandom-v0",
    "myo-obj-hold": "myoHandObjHoldFixed-v0",
    "myo-obj-hold-hard": "myoHandObjHoldRandom-v0",
    "myo-key-turn": "myoHandKeyTurnFixed-v0",
    "myo-key-turn-hard": "myoHandKeyTurnRandom-v0",
    "myo-pen-twirl": "myoHandPenTwirlFixed-v0",
    "myo-pen-twirl-hard": "myoHandPenTwirlRandom-v0",
}


_HARMLESS = "empty prefix"  # "Attaching a spec with an empty prefix may prevent the model from being saved"


@contextmanager
def _quiet_model_build() -> Iterator[None]:
    """Silence the warning every MyoSuite 3 build emits about attaching an MjSpec with an empty prefix (it
    concerns saving the spec, which we never do). MuJoCo would print it and append it to ./MUJOCO_LOG.TXT in
    the user's working directory; other MuJoCo warnings are passed on as Python warnings."""

    def on_warning(message: str) -> None:
        if _HARMLESS not in message:
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(on_warning)
    try:
        with warnings.catch_warnings():
            # the bindings repeat the same message as a Python UserWarning
            warnings.filterwarnings("ignore", message=f".*{_HARMLESS}.*")
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


class MyoSuiteEnv(MujocoRenderWrapper):
    """A MyoSuite env whose own episode ends are ignored, with rendering from the hand_side_inter camera.

    The reference never ends a MyoSuite episode early: neither on MyoSuite's task-specific termination (e.g.
    the pen or object dropped) nor on its own horizon (75, 200 or 50 steps for some tasks) nor on MyoSuite 3's
    instability check. Only the 100-step TimeLimit of :func:`make` ends an episode.
    """

    def __init__(self, env: gym.Env, render_size: int = RENDER_SIZE) -> None:
        super().__init__(env)
        self.render_size = render_size

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, dict(info)

    def step(self, action):
        obs, reward, _terminated, _truncated, info = self.env.step(action)
        return obs, float(reward), False, False, info

    # gymnasium annotates render() as returning an unbound TypeVar, which no concrete override can match.
    def render(self, size: int | None = None) -> np.ndarray:  # type: ignore[override]
        """RGB frame (size x size x 3, uint8), without shadows and reflections (faster on CPU renderers)."""
        sim: Any = self.env.unwrapped  # MyoSuite's MuJoCo env (untyped): model and data
        return self._frame(sim.model, sim.data, size or self.render_size, RENDER_CAMERA).copy()


def make(task: str, cfg: Config) -> tuple[gym.Env, EnvSpec]:
    """Build a MyoSuite hand task with the reference settings (no action repeat, 100 agent steps, success =
    ``solved`` at the final step), seeded with ``cfg.seed`` at the first reset. State observations only."""
    require_state_obs(cfg, task, "MyoSuite")
    if task not in TASKS:
        from .registry import UnknownTaskError

        raise UnknownTaskError(f"unknown MyoSuite task {task!r}; known: {', '.join(TASKS)}")
    with _quiet_model_build():
        # Its inner TimeLimit is set to our limit so that it agrees with ours (its flags are ignored anyway).
        base = gym.make(TASKS[task], max_episode_steps=EPISODE_LENGTH)
    env: gym.Env = MyoSuiteEnv(base)
    env = NormalizeActions(env)  # MyoSuite already takes [-1, 1] (normalize_act=True); this clips and casts
    env = SuccessInfo(env, key="solved")
    env = Float32Obs(env)
    env = TimeLimit(env, max_episode_steps=EPISODE_LENGTH)
    env = SeedOnFirstReset(env, cfg.seed)
    return env, EnvSpec.of(
        env, task, "myosuite", EPISODE_LENGTH,
        action_repeat=1, can_terminate=False, has_success=True,
    )
