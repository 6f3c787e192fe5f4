"""Gymnasium adapter: any registered Gymnasium env (``task=gym/<id>``) and user environments
(``task=module:factory`` or a name given to :func:`tdmpc2.envs.register`).

Settings: actions in [-1, 1] rescaled to the env's Box bounds, no action repeat, episodes limited to the env's
own TimeLimit (``env.spec.max_episode_steps``; else the registered limit; else 1000 agent steps),
``terminated`` and ``truncated`` kept apart (these envs may terminate, e.g. Hopper falling), and observations
flattened to float32.

Hyperparameters are left alone. The reference's Gymnasium MuJoCo tasks (spec §4.6) silently set
``discount_max=0.99`` and ``rho=0.7``; we do not change the user's configuration behind their back, so pass
``discount_max=0.99 rho=0.7`` on the command line to reproduce that setup.

This module also holds small helpers shared by the Meta-World, MyoSuite and ManiSkill adapters
(:class:`SeedOnFirstReset`, :func:`mujoco_renderer`, :class:`MujocoRenderWrapper`, :func:`require_state_obs`);
it imports only gymnasium.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # gymnasium MuJoCo envs render through mujoco; glfw needs a display

import difflib
import importlib
import inspect
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import FlattenObservation, TimeLimit

from .spec import EnvSpec
from .wrappers import Float32Obs, NormalizeActions, SuccessInfo

if TYPE_CHECKING:
    from ..config import Config

DEFAULT_EPISODE_LENGTH = 1000  # agent steps, for envs without a time limit of their own (as in the reference)


# --- helpers shared by the non-DMC adapters -----------------------------------------------------------------


def require_state_obs(cfg: Config, task: str, domain: str) -> None:
    """Raise ValueError unless ``cfg.obs == "state"``: pixel observations exist for DMControl only."""
    if cfg.obs != "state":
        raise ValueError(
            f"obs={cfg.obs} is not supported for {domain} task {task!r}: pixel observations are implemented "
            "for DMControl tasks only; use obs=state"
        )


class SeedOnFirstReset(gym.Wrapper):
    """Seed the env with the run's seed at its first ``reset()`` (and its action space at construction).

    Gymnasium envs are seeded through ``reset(seed=...)``; a trainer that calls plain ``reset()`` would
    otherwise get an unseeded (non-reproducible) first episode. Later resets without a seed continue the env's
    own RNG, so a whole run is reproducible from ``cfg.seed``. An explicit ``reset(seed=...)`` always wins.
    """

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env)
        self._seed = int(seed)
        self._seeded = False
        self.action_space.seed(self._seed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None and not self._seeded:
            seed = self._seed
        self._seeded = True
        return self.env.reset(seed=seed, options=options)


def mujoco_renderer(model, size: int):
    """A ``mujoco.Renderer`` (size x size) without shadows and reflections, which cost ~10x on CPU renderers.

    MuJoCo picks its OpenGL backend when ``mujoco`` is first imported. If that happened before MUJOCO_GL was
    set (e.g. a simulator package imported mujoco first) and there is no display, the pick is glfw, which
    cannot work headless; we then switch to the backend that MUJOCO_GL names now (egl by default).
    """
    import mujoco
    from mujoco.rendering.classic import gl_context

    wanted = os.environ.get("MUJOCO_GL", "").lower()
    if getattr(gl_context, "_MUJOCO_GL", None) in ("", "glfw") and not os.environ.get("DISPLAY"):
        try:
            if wanted == "egl":
                from mujoco.egl import GLContext
            elif wanted == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                GLContext = None
            if GLContext is not None:
                gl_context.GLContext = GLContext
                gl_context._MUJOCO_GL = wanted
        except (ImportError, OSError, AttributeError):  # keep mujoco's own choice and its error message
            pass
    renderer = mujoco.Renderer(model, size, size)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return renderer


class MujocoRenderWrapper(gym.Wrapper):
    """A wrapper that renders its simulator's frames with one cached :func:`mujoco_renderer`, made again when
    the frame size changes and closed with the env (a renderer holds a GL context, which must not leak)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._renderer: Any = None  # a mujoco.Renderer, made at the first frame

    def _frame(self, model: Any, data: Any, size: int, camera: str | int) -> np.ndarray:
        """The frame (size x size x 3, uint8) of ``camera`` in the scene of ``model`` and ``data``; a view into
        the renderer's buffer, which the next frame overwrites: copy it if it is kept."""
        if self._renderer is None or (self._renderer.height, self._renderer.width) != (size, size):
            self._close_renderer()
            self._renderer = mujoco_renderer(model, size)
        self._renderer.update_scene(data, camera=camera)
        return self._renderer.render()

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def close(self) -> None:
        self._close_renderer()
        super().close()


# --- building the env ---------------------------------------------------------------------------------------


def _unknown(message: str):
    from .registry import UnknownTaskError

    return UnknownTaskError(message)


def _make_registered(env_id: str) -> gym.Env:
    """``gym.make(env_id)``, with rgb_array rendering where supported; unknown ids get suggestions."""
    try:
        try:
            return gym.make(env_id, render_mode="rgb_array")
        except TypeError:  # the env's constructor takes no render_mode
            return gym.make(env_id)
    except gym.error.DependencyNotInstalled as e:  # e.g. Box2D envs without gymnasium[box2d]
        from .registry import MissingExtraError

        raise MissingExtraError(f"Gymnasium environment {env_id!r} needs a missing package: {e}") from e
    except gym.error.Error as e:  # NameNotFound, VersionNotFound, NamespaceNotFound, DeprecatedEnv, ...
        ids = [k for k in gym.registry if isinstance(k, str)]
        close = difflib.get_close_matches(env_id, ids, n=5, cutoff=0.6)
        hint = f" Did you mean: {', '.join('gym/' + c for c in close)}?" if close else ""
        raise _unknown(f"unknown Gymnasium environment {env_id!r} ({e}).{hint}") from e


def _resolve_entry_point(task: str) -> Callable[..., Any]:
    """Import ``module.path:attr.path`` and return the attribute."""
    module_name, _, attr_path = task.partition(":")
    if not module_name or not attr_path:
        raise _unknown(f"entry points look like module.path:factory, got {task!r}")
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        # Only a missing *target* module is a bad task name; a dependency missing inside it is another error.
        if e.name is not None and module_name.startswith(e.name):
            raise _unknown(f"cannot import module {module_name!r} of entry point {task!r}: {e}") from e
        raise
    for part in attr_path.split("."):
        if not hasattr(obj, part):
            raise _unknown(f"module {module_name!r} has no attribute {attr_path!r} (entry point {task!r})")
        obj = getattr(obj, part)
    if not callable(obj):
        raise _unknown(f"entry point {task!r} is not callable")
    return obj


def _call_factory(factory: Callable[..., Any], seed: int, task: str) -> gym.Env:
    """Call a user factory, passing ``seed=`` when it accepts that keyword."""
    try:
        params = inspect.signature(factory).parameters
        takes_seed = "seed" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    except (TypeError, ValueError):  # builtins / C callables without a signature
        takes_seed = False
    env = factory(seed=seed) if takes_seed else factory()
    if not isinstance(env, gym.Env):
        raise TypeError(f"the factory of task {task!r} returned {type(env).__name__}, not a gymnasium.Env")
    return env


def _own_time_limit(env: gym.Env) -> int | None:
    """The TimeLimit the env already carries (``env.spec.max_episode_steps``), if any."""
    spec = getattr(env, "spec", None)
    steps = getattr(spec, "max_episode_steps", None)
    if steps is None:  # a factory may build TimeLimit itself without a registered spec
        e = env
        while isinstance(e, gym.Wrapper):
            if isinstance(e, TimeLimit):
                return int(e._max_episode_steps)
            e = e.env
    return int(steps) if steps is not None else None


def _check_spaces(env: gym.Env, task: str) -> gym.Env:
    """Require a bounded Box action space; flatten structured/multi-dimensional float observations."""
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(
            f"task {task!r} has action space {space}: TD-MPC2 needs a continuous gymnasium.spaces.Box action "
            "space (discrete actions are not supported)"
        )
    if len(space.shape) != 1:
        raise TypeError(f"task {task!r} has a {space.shape}-shaped action space; TD-MPC2 needs a 1-D Box")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise ValueError(f"task {task!r} has unbounded actions ({space}); they cannot be rescaled to [-1, 1]")
    obs = env.observation_space
    if isinstance(obs, gym.spaces.Box) and obs.dtype == np.uint8 and len(obs.shape) >= 2:
        raise ValueError(
            f"task {task!r} has image observations {obs}: pixel observations exist for DMControl only"
        )
    if not (isinstance(obs, gym.spaces.Box) and len(obs.shape) == 1):
        try:
            env = FlattenObservation(env)  # Dict / Tuple / (n, m) Box -> one float vector
        except Exception as e:
            raise TypeError(f"task {task!r}: cannot flatten its observation space {obs} ({e})") from e
    return env


def make(task: str, cfg: Config) -> tuple[gym.Env, EnvSpec]:
    """Build ``gym/<id>``, a registered custom name, or a ``module:factory`` entry point.

    Returns the wrapped env (actions in [-1, 1], float32 observations, ``info["success"]``, seeded with
    ``cfg.seed`` at the first reset) and its EnvSpec (``can_terminate=True``, no action repeat).
    """
    from .registry import CUSTOM

    require_state_obs(cfg, task, "Gymnasium" if task.startswith("gym/") else "custom")
    limit: int | None = None
    if task.startswith("gym/"):
        domain = "gym"
        env = _make_registered(task.removeprefix("gym/"))
    elif task in CUSTOM:
        domain = "custom"
        factory, limit = CUSTOM[task]
        env = _call_factory(factory, cfg.seed, task)
    elif ":" in task:
        domain = "custom"
        env = _call_factory(_resolve_entry_point(task), cfg.seed, task)
    else:
        raise _unknown(f"the Gymnasium adapter does not serve task {task!r}")
    try:
        env = _check_spaces(env, task)
    except Exception:
        env.close()
        raise

    own = _own_time_limit(env)
    # A registered limit longer than the env's own TimeLimit cannot extend it: episodes end at the shorter.
    limits = [x for x in (limit, own) if x is not None]
    episode_length = min(limits) if limits else DEFAULT_EPISODE_LENGTH
    env = NormalizeActions(env)
    env = SuccessInfo(env)  # passes a success flag through when the env reports one, else 0.0
    env = Float32Obs(env)
    if own is None or episode_length < own:
        env = TimeLimit(env, max_episode_steps=episode_length)
    env = SeedOnFirstReset(env, cfg.seed)
    return env, EnvSpec.of(
        env, task, domain, episode_length,
        action_repeat=1, can_terminate=True, has_success=False,
    )
