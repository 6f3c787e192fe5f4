"""Pixel observations: the default (render=reference) is dm_control's own rendering; render=fast differs."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: headless rendering

import numpy as np
import pytest

from tdmpc2.config import ConfigError, parse_overrides
from tdmpc2.envs import make_env


def _frames_after(render: str, steps: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """The newest (3, 64, 64) frame of an obs=rgb cartpole after ``steps`` steps, and the physics state."""
    env, spec = make_env(parse_overrides(["task=cartpole-swingup", "obs=rgb", f"render={render}", "seed=3"]))
    assert spec.obs_shape == (9, 64, 64)
    obs, _ = env.reset(seed=3)
    for _ in range(steps):
        obs, *_ = env.step(np.full(spec.action_dim, 0.7, dtype=np.float32))
    state = env.unwrapped.physics.get_state().copy()
    env.close()
    return obs[-3:], state


@pytest.mark.slow  # renders
def test_default_render_is_dm_control_physics_render():
    """With the defaults, the frame the agent sees is exactly what dm_control's physics.render gives for the same
    state of a freshly loaded suite task (the reference's pixels: MSAA, shadows, reflections)."""
    from dm_control import suite

    assert parse_overrides([]).render == "reference"
    frame, state = _frames_after("reference")
    dm_env = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
    physics = dm_env.physics
    with physics.reset_context():
        physics.set_state(state)
    expected = physics.render(64, 64, camera_id=0).transpose(2, 0, 1)
    np.testing.assert_array_equal(frame, expected)


@pytest.mark.slow  # renders
def test_fast_render_gives_other_images_of_the_same_state():
    reference, state_ref = _frames_after("reference")
    fast, state_fast = _frames_after("fast")
    np.testing.assert_array_equal(state_ref, state_fast)  # same trajectory: only the rendering differs
    assert fast.shape == reference.shape and fast.dtype == np.uint8
    diff = np.abs(fast.astype(np.int16) - reference.astype(np.int16))
    assert (diff > 8).mean() > 0.01, "render=fast should drop shadows/reflections/MSAA visibly"


def test_render_key_is_validated():
    with pytest.raises(ConfigError, match="render='pretty' is not allowed; choose one of: reference, fast"):
        parse_overrides(["render=pretty"])
