"""Custom walker tasks: walk-backwards and run-backwards."""

from __future__ import annotations

import numpy as np
from dm_control.rl import control
from dm_control.suite import walker as upstream
from dm_control.utils import rewards

from . import _xml

# Upstream walker: 0.025 s control timestep (10 substeps of 0.0025 s), 25 s -> 1000 control steps.
_TIME_LIMIT = 25.0
_CONTROL_TIMESTEP = 0.025

_STAND_HEIGHT = 1.2
_WALK_SPEED = 1.0
_RUN_SPEED = 8.0
_INF = float("inf")


class MoveBackwards(upstream.PlanarWalker):
    """Upstream walk/run reward mirrored in x: stand upright and move at <= -move_speed."""

    def get_reward(self, physics: upstream.Physics) -> float:
        """Return ``stand * (5 * move + 1) / 6``, the upstream shape with the speed bound negated."""
        standing = rewards.tolerance(
            physics.torso_height(), bounds=(_STAND_HEIGHT, _INF), margin=_STAND_HEIGHT / 2
        )
        upright = (1 + physics.torso_upright()) / 2
        stand = (3 * standing + upright) / 4
        move = rewards.tolerance(
            physics.horizontal_velocity(),
            bounds=(-_INF, -self._move_speed),
            margin=self._move_speed / 2,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return float(stand * (5 * move + 1) / 6)


def _environment(move_speed: float, random: int | np.random.RandomState | None) -> control.Environment:
    # Wider floor so that a walker running backwards stays on the rendered ground.
    xml, assets = _xml.upstream_model("walker.xml", geom_sizes={"floor": "500 .8 .2"})
    physics = upstream.Physics.from_xml_string(xml, assets)
    task = MoveBackwards(move_speed=move_speed, random=random)
    return control.Environment(physics, task, time_limit=_TIME_LIMIT, control_timestep=_CONTROL_TIMESTEP)


def walk_backwards(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build walker-walk-backwards (target speed -1 m/s)."""
    return _environment(_WALK_SPEED, random)


def run_backwards(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build walker-run-backwards (target speed -8 m/s)."""
    return _environment(_RUN_SPEED, random)
