"""Custom pendulum task: spin."""

from __future__ import annotations

import numpy as np
from dm_control.rl import control
from dm_control.suite import pendulum as upstream
from dm_control.utils import rewards

from . import _xml

# Upstream pendulum: physics timestep 0.02 s is the control timestep, 20 s -> 1000 control steps.
_TIME_LIMIT = 20.0

_SPIN_SPEED = 9.0  # rad/s
_INF = float("inf")


class Spin(upstream.SwingUp):
    """Spin the pole as fast as possible in either direction (swing-up init and observations)."""

    def get_reward(self, physics: upstream.Physics) -> float:
        """Return 1 at ``|omega| >= 9`` rad/s, 0.5 at 4.5 rad/s, falling linearly to 0 at rest."""
        return float(
            rewards.tolerance(
                float(np.abs(physics.angular_velocity()).item()),
                bounds=(_SPIN_SPEED, _INF),
                margin=_SPIN_SPEED / 2,
                value_at_margin=0.5,
                sigmoid="linear",
            )
        )


def spin(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build pendulum-spin."""
    xml, assets = _xml.upstream_model("pendulum.xml", geom_sizes={"floor": "2 2 .2"})
    physics = upstream.Physics.from_xml_string(xml, assets)
    return control.Environment(physics, Spin(random=random), time_limit=_TIME_LIMIT)
