"""Custom hopper task: hop-backwards."""

from __future__ import annotations

import numpy as np
from dm_control.rl import control
from dm_control.suite import hopper as upstream
from dm_control.utils import rewards

from . import _xml

# Upstream hopper: 0.02 s control timestep (4 substeps of 0.005 s), 20 s -> 1000 control steps.
_TIME_LIMIT = 20.0
_CONTROL_TIMESTEP = 0.02

_STAND_HEIGHT = 0.6
# Half of the forward hop task's +2 m/s: hopping backwards is harder for this body.
_HOP_BACKWARDS_SPEED = 1.0
_INF = float("inf")


class HopBackwards(upstream.Hopper):
    """Hop in the -x direction while keeping the torso between 0.6 and 2 m above the foot."""

    def __init__(self, random: int | np.random.RandomState | None = None) -> None:
        """Create the task (upstream init and observations, custom reward)."""
        super().__init__(hopping=True, random=random)

    def get_reward(self, physics: upstream.Physics) -> float:
        """Return ``standing * hopping``; standing is an indicator (margin 0)."""
        standing = rewards.tolerance(physics.height(), bounds=(_STAND_HEIGHT, 2))
        hopping = rewards.tolerance(
            physics.speed(),
            bounds=(-_INF, -_HOP_BACKWARDS_SPEED),
            margin=_HOP_BACKWARDS_SPEED / 2,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return float(standing * hopping)


def hop_backwards(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build hopper-hop-backwards."""
    xml, assets = _xml.upstream_model(
        "hopper.xml", geom_sizes={"floor": "50 1 .2"}, subtreelinvel_body="torso"
    )
    physics = upstream.Physics.from_xml_string(xml, assets)
    return control.Environment(
        physics, HopBackwards(random=random), time_limit=_TIME_LIMIT, control_timestep=_CONTROL_TIMESTEP
    )
