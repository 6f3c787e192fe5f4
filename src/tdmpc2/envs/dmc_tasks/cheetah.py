"""Custom cheetah tasks: run-backwards, run-front, run-back and jump."""

from __future__ import annotations

import numpy as np
from dm_control.rl import control
from dm_control.suite import cheetah as upstream
from dm_control.utils import rewards

from . import _xml

# Upstream cheetah: physics timestep 0.01 s (from the XML) is also the control timestep, and a 10 s
# limit gives 1000 control steps.
_TIME_LIMIT = 10.0

_BACKWARDS_SPEED = 8.0
_ON_LEGS_SPEED = 6.0
_UP_HEIGHT = 1.2
_UP_MARGIN = 0.6
# Jumping in place: horizontal speed within +-0.5 m/s counts as "in place".
_IN_PLACE_SPEED = 0.5
_INF = float("inf")


class Physics(upstream.Physics):
    """Cheetah physics with body-height accessors used by the custom rewards."""

    def body_height(self, body: str) -> float:
        """Return the world z coordinate of `body`'s frame origin."""
        return float(self.named.data.xpos[body, "z"])


def _physics() -> Physics:
    # A longer ground plane only changes rendering (MuJoCo planes collide as infinite planes), but it
    # keeps a backwards-running cheetah on visible floor.
    xml, assets = _xml.upstream_model(
        "cheetah.xml", geom_sizes={"ground": "200 .8 .5"}, subtreelinvel_body="torso"
    )
    return Physics.from_xml_string(xml, assets)


def _up(physics: Physics, body: str) -> float:
    return rewards.tolerance(physics.body_height(body), bounds=(_UP_HEIGHT, _INF), margin=_UP_MARGIN)


class RunBackwards(upstream.Cheetah):
    """Run in the -x direction; reward 1 at speeds <= -8 m/s, falling linearly to 0 at rest."""

    def get_reward(self, physics: Physics) -> float:
        """Return the linear backwards-speed reward."""
        return float(
            rewards.tolerance(
                physics.speed(),
                bounds=(-_INF, -_BACKWARDS_SPEED),
                margin=_BACKWARDS_SPEED,
                value_at_margin=0,
                sigmoid="linear",
            )
        )


class RunOnLegs(upstream.Cheetah):
    """Run forward balanced on one pair of legs, keeping the other foot and the torso high."""

    def __init__(self, raised_foot: str, random: int | np.random.RandomState | None = None) -> None:
        """Create the task; `raised_foot` is ``'bfoot'`` (run on front legs) or ``'ffoot'`` (hind legs)."""
        self._raised_foot = raised_foot
        super().__init__(random=random)

    def get_reward(self, physics: Physics) -> float:
        """Return ``up * (5 * speed + 1) / 6`` with up weighting the raised foot 3:2 over the torso."""
        up = (3 * _up(physics, self._raised_foot) + 2 * _up(physics, "torso")) / 5
        speed = rewards.tolerance(
            physics.speed(),
            bounds=(_ON_LEGS_SPEED, _INF),
            margin=_ON_LEGS_SPEED,
            value_at_margin=0,
            sigmoid="linear",
        )
        return float(up * (5 * speed + 1) / 6)


class Jump(upstream.Cheetah):
    """Get the torso and both feet high while staying roughly in place."""

    def get_reward(self, physics: Physics) -> float:
        """Return the mean over both feet of ``(5 * height + in_place) / 6``."""
        in_place = rewards.tolerance(
            physics.speed(),
            bounds=(-_IN_PLACE_SPEED, _IN_PLACE_SPEED),
            margin=_IN_PLACE_SPEED,
            value_at_margin=0,
            sigmoid="linear",
        )
        torso_z = physics.body_height("torso")
        total = 0.0
        for foot in ("bfoot", "ffoot"):
            height = rewards.tolerance(
                (torso_z + physics.body_height(foot)) / 2, bounds=(_UP_HEIGHT, _INF), margin=_UP_MARGIN
            )
            total += (5 * height + in_place) / 6
        return float(total / 2)


def _environment(task: upstream.Cheetah) -> control.Environment:
    return control.Environment(_physics(), task, time_limit=_TIME_LIMIT)


def run_backwards(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build cheetah-run-backwards."""
    return _environment(RunBackwards(random=random))


def run_front(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build cheetah-run-front (back foot raised, running on the front legs)."""
    return _environment(RunOnLegs(raised_foot="bfoot", random=random))


def run_back(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build cheetah-run-back (front foot raised, running on the hind legs)."""
    return _environment(RunOnLegs(raised_foot="ffoot", random=random))


def jump(random: int | np.random.RandomState | None = None) -> control.Environment:
    """Build cheetah-jump."""
    return _environment(Jump(random=random))
