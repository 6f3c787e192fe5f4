"""The 11 custom DeepMind Control tasks introduced with TD-MPC2, built on dm_control's task API.

Each task reuses the upstream suite domain (physics, initialization, observations, timesteps and the
1000-control-step time limit) and swaps in its own reward, with a few cosmetic XML changes (longer
floors, an explicit torso velocity sensor) and, for reacher-three, a new three-link arm model.

Usage::

    env = load("cheetah-run-backwards", seed=0)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from dm_control.rl import control

from . import cheetah, cup, hopper, pendulum, reacher, walker

_Builder = Callable[[int | np.random.RandomState | None], control.Environment]

_BUILDERS: dict[str, _Builder] = {
    "cheetah-jump": cheetah.jump,
    "cheetah-run-back": cheetah.run_back,
    "cheetah-run-backwards": cheetah.run_backwards,
    "cheetah-run-front": cheetah.run_front,
    "cup-spin": cup.spin,
    "hopper-hop-backwards": hopper.hop_backwards,
    "pendulum-spin": pendulum.spin,
    "reacher-three-easy": reacher.three_easy,
    "reacher-three-hard": reacher.three_hard,
    "walker-run-backwards": walker.run_backwards,
    "walker-walk-backwards": walker.walk_backwards,
}

TASKS: frozenset[str] = frozenset(_BUILDERS)

__all__ = ["TASKS", "load"]


def load(name: str, seed: int | None = None) -> control.Environment:
    """Build the custom task `name` (e.g. ``'cheetah-run-backwards'``) with task random state `seed`.

    The physics timestep, control timestep and 1000-control-step time limit are those of the
    upstream domain. Raises ``KeyError`` (listing the valid names) for an unknown `name`.
    """
    try:
        builder = _BUILDERS[name]
    except KeyError:
        valid = ", ".join(sorted(TASKS))
        raise KeyError(f"unknown custom DMC task {name!r}; valid names: {valid}") from None
    return builder(seed)
