"""Custom reacher tasks: a three-link planar arm with a sparse reaching reward (easy / hard)."""

from __future__ import annotations

import numpy as np
from dm_control.rl import control
from dm_control.suite import reacher as upstream

from . import _xml

# Same as upstream reacher: physics timestep 0.02 s is the control timestep, 20 s -> 1000 steps.
_TIME_LIMIT = 20.0

_BIG_TARGET = 0.05
_SMALL_TARGET = 0.015


class Physics(upstream.Physics):
    """Reacher physics; the geom names ('finger', 'target') match upstream, so its helpers apply."""


class ReachThree(upstream.Reacher):
    """Reach a random target with the three-link arm.

    Initialization and observations follow upstream Reacher: random joint angles (uniform in the
    limits, or in [-pi, pi] for the unlimited shoulder0) and a target at a uniform random angle and
    radius U(0.05, 0.20). Observations are position(3) + to_target(2) + velocity(3).
    """

    def get_reward(self, physics: Physics) -> float:
        """Return 1 iff the finger touches the target (centre distance <= sum of the radii), else 0."""
        radii = physics.named.model.geom_size[["target", "finger"], 0].sum()
        return float(physics.finger_to_target_dist() <= radii)


def _environment(target_size: float, random: int | np.random.RandomState | None) -> control.Environment:
    physics = Physics.from_xml_string(*_xml.local_model("reacher_three.xml"))
    task = ReachThree(target_size=target_size, random=random)
    return control.Environment(physics, task, time_limit=_TIME_LIMIT)


def three_easy(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build reacher-three-easy (target radius 0.05)."""
    return _environment(_BIG_TARGET, random)


def three_hard(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build reacher-three-hard (target radius 0.015)."""
    return _environment(_SMALL_TARGET, random)
