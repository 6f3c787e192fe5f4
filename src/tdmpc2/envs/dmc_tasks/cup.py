"""Custom ball-in-cup task: spin (swing the ball fast and far while it is outside the cup)."""

from __future__ import annotations

import collections

import numpy as np
from dm_control.rl import control
from dm_control.suite import ball_in_cup as upstream
from dm_control.suite import base
from dm_control.utils import rewards

from . import _xml

# Upstream ball_in_cup: 0.02 s control timestep (10 substeps of the default 0.002 s), 20 s -> 1000.
_TIME_LIMIT = 20.0
_CONTROL_TIMESTEP = 0.02

# Most episodes start with the ball resting in the cup so the agent must learn to get it out.
_P_START_INSIDE = 0.9
_FAR_DISTANCE = 0.5
_FAST_SPEED = 6.0
_INF = float("inf")


class Physics(upstream.Physics):
    """Ball-in-cup physics with the ball's planar velocity."""

    def ball_velocity(self) -> np.ndarray:
        """Return the ball's (x, z) velocity; its slide joints are world-aligned."""
        return self.named.data.qvel[["ball_x", "ball_z"]].copy()


class Spin(base.Task):
    """Keep the ball out of the cup, far from the cup's target and moving fast."""

    def __init__(self, random: int | np.random.RandomState | None = None) -> None:
        """Create the task with task random state `random`."""
        super().__init__(random=random)

    def initialize_episode(self, physics: Physics) -> None:
        """Place the ball inside the cup (p=0.9) or anywhere (p=0.1), resampling until contact-free."""
        inside = self.random.uniform() < _P_START_INSIDE
        if inside:
            # The cup joints are at their reset pose here, so the target box's world position can be
            # read once. Positions are drawn from the box shrunk by the ball radius, which is exactly
            # the region where `in_target()` holds.
            physics.after_reset()
            target = physics.named.data.site_xpos["target", ["x", "z"]].copy()
            half = physics.named.model.site_size["target", [0, 2]] - physics.named.model.geom_size["ball", 0]
            # Slide-joint positions are offsets from the ball body's rest position.
            rest = physics.named.model.body_pos["ball", ["x", "z"]].copy()
        penetrating = True
        while penetrating:
            if inside:
                ball_x, ball_z = target + self.random.uniform(-half, half) - rest
            else:
                # Upstream catch-task ranges.
                ball_x, ball_z = self.random.uniform(-0.2, 0.2), self.random.uniform(0.2, 0.5)
            physics.named.data.qpos["ball_x"] = ball_x
            physics.named.data.qpos["ball_z"] = ball_z
            physics.after_reset()
            penetrating = physics.data.ncon > 0
        super().initialize_episode(physics)

    def get_observation(self, physics: Physics) -> collections.OrderedDict:
        """Return cup and ball positions (4) and velocities (4)."""
        obs = collections.OrderedDict()
        obs["position"] = physics.position()
        obs["velocity"] = physics.velocity()
        return obs

    def get_reward(self, physics: Physics) -> float:
        """Return ``(1 - in_cup) * (far + 2 * fast) / 3``."""
        far = rewards.tolerance(
            np.linalg.norm(physics.ball_to_target()),
            bounds=(_FAR_DISTANCE, _INF),
            margin=_FAR_DISTANCE / 2,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        fast = rewards.tolerance(
            np.linalg.norm(np.abs(physics.ball_velocity())),
            bounds=(_FAST_SPEED, _INF),
            margin=_FAST_SPEED / 2,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return float((1 - physics.in_target()) * (far + 2 * fast) / 3)


def spin(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build cup-spin."""
    physics = Physics.from_xml_string(*_xml.upstream_model("ball_in_cup.xml"))
    return control.Environment(
        physics, Spin(random=random), time_limit=_TIME_LIMIT, control_timestep=_CONTROL_TIMESTEP
    )
