"""ManiSkill3 adapter (spec §4.4, environments.md §7): mani-skill 3.0.1, SAPIEN 3.0.3, state observations.

The paper used ManiSkill2 (mani-skill2 0.4.1), which cannot be installed next to the other simulators
(numpy < 1.24, sapien 2) and finds no usable Vulkan device on a CPU. Its five tasks map to ManiSkill3 so:

==============  ===================  ================  ======================================================
task            ManiSkill3 env       control mode      note
==============  ===================  ================  ======================================================
lift-cube       PickCube-v1          pd_ee_delta_pos   ManiSkill3 has no LiftCube (see below)
pick-cube       PickCube-v1          pd_ee_delta_pos
stack-cube      StackCube-v1         pd_ee_delta_pos
pick-ycb        PickSingleYCB-v1     pd_ee_delta_pose  needs the "ycb" asset download (~1 GB unpacked)
turn-faucet     TurnFaucet-v1        pd_ee_delta_pose  needs the "partnet_mobility_faucet" asset download
==============  ===================  ================  ======================================================

``lift-cube``: ManiSkill2's LiftCube-v0 asks to grasp a cube and raise it 0.2 m. Of the two ManiSkill3
candidates, PickCube-v1 (grasp a cube and carry it to a goal point in the air) contains exactly that skill
with the same robot, object and control mode, while LiftPegUpright-v1 is a different skill (re-orienting a
lying peg to stand upright, no lifting off the table). So lift-cube is PickCube-v1 and is the same task as
pick-cube here.

Any other ManiSkill3 environment is available as ``maniskill/<EnvId>`` (e.g. ``maniskill/PushCube-v1``) with
its default control mode. Settings for all: actions in [-1, 1] rescaled to the controller's bounds, action
repeat 2, 100 agent steps per episode, ``info["success"]`` = ManiSkill's success flag at the final simulator
step, rewards of ManiSkill3's default reward mode (``normalized_dense`` where supported; TurnFaucet-v1 only
has ``sparse``).

Termination: ManiSkill3 sets ``terminated`` when the task succeeds (or fails). We do **not** end episodes on
success: the paper-era reference ignored ManiSkill's done flag (episodes always ran 100 agent steps and
success was read at the final step); ending on success would make the agent's value of success zero after that
step, so a policy could prefer hovering near success to collect dense reward; and the later reference that
reported it as termination had to force ``episodic=true``. A task's *failure* flag (``info["fail"]``, e.g. a
robot falling over, absent from the five paper tasks) is a true terminal state and is reported as
``terminated``.

ManiSkill3 needs a Vulkan device even for state observations. On a CPU, install Mesa 25 lavapipe with
``scripts/install_vulkan_cpu.sh``; this module uses its folder automatically (see :func:`configure_vulkan`).
"""

from __future__ import annotations

import ctypes
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from .gymnasium import SeedOnFirstReset, require_state_obs
from .spec import EnvSpec
from .wrappers import ActionRepeat, NormalizeActions, SuccessInfo

if TYPE_CHECKING:
    from ..config import Config

ACTION_REPEAT = 2
EPISODE_LENGTH = 100  # agent steps (200 simulator control steps)
RENDER_SIZE = 384

TASKS: dict[str, tuple[str, str]] = {
    "lift-cube": ("PickCube-v1", "pd_ee_delta_pos"),
    "pick-cube": ("PickCube-v1", "pd_ee_delta_pos"),
    "stack-cube": ("StackCube-v1", "pd_ee_delta_pos"),
    "pick-ycb": ("PickSingleYCB-v1", "pd_ee_delta_pose"),
    "turn-faucet": ("TurnFaucet-v1", "pd_ee_delta_pose"),
}

INSTALL_HINT = (
    "ManiSkill3 (SAPIEN 3) needs a Vulkan device, even for state observations. With a GPU, install its "
    "Vulkan driver (NVIDIA: the driver's libnvidia-vulkan / nvidia_icd.json). On a CPU-only Debian 12 "
    "machine, run `scripts/install_vulkan_cpu.sh` from the tdmpc2 repository: it installs libvulkan1 and a "
    "private Mesa 25 lavapipe into ~/.cache/tdmpc2-vulkan, which tdmpc2 then uses automatically (or export "
    "the VK_ICD_FILENAMES and LD_LIBRARY_PATH lines it prints). Debian 12's own mesa-vulkan-drivers "
    "(Mesa 22) is too old for SAPIEN 3."
)


def vulkan_dir() -> Path:
    """Folder of scripts/install_vulkan_cpu.sh: ``$TDMPC2_VULKAN_DIR``, else ``~/.cache/tdmpc2-vulkan``."""
    return Path(os.environ.get("TDMPC2_VULKAN_DIR") or Path.home() / ".cache" / "tdmpc2-vulkan")


def configure_vulkan() -> bool:
    """Point the Vulkan loader at the private lavapipe of install_vulkan_cpu.sh when the user set nothing.

    Must run before SAPIEN first creates its Vulkan instance (not merely before ``import sapien``: importing
    it does not touch Vulkan, so this works even though the registry imports mani_skill first). The loader
    reads VK_ICD_FILENAMES when the instance is created, so setting it in os.environ is enough.
    LD_LIBRARY_PATH is only read at process start, so it is extended for child processes, and the private
    libdrm (lavapipe 25 is built against a newer libdrm than Debian 12 ships) is preloaded by absolute path.
    Returns True if it set anything.
    """
    if os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES"):
        return False
    folder = vulkan_dir()
    icd = folder / "lvp_icd_local.json"
    if not icd.is_file():
        return False
    os.environ["VK_ICD_FILENAMES"] = str(icd)
    libs = sorted((folder / "root" / "usr" / "lib").glob("*-linux-gnu"))
    if libs:
        lib = str(libs[0])
        paths = [p for p in os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep) if p]
        if lib not in paths:
            os.environ["LD_LIBRARY_PATH"] = os.pathsep.join([lib, *paths])
        for name in ("libdrm.so.2", "libdrm_amdgpu.so.1"):
            try:
                ctypes.CDLL(str(libs[0] / name), mode=ctypes.RTLD_GLOBAL)
            except OSError:  # best effort: lavapipe also runs on Debian 12's libdrm
                pass
    return True


configure_vulkan()

import mani_skill.envs  # noqa: E402, F401  (after configure_vulkan; registers the ManiSkill3 env ids)
import torch  # noqa: E402

# ManiSkill 3.0.1 calls np.isnan on a torch tensor for every action; numpy 2 warns about it on every step.
warnings.filterwarnings("ignore", message=r"__array_wrap__ must accept", category=DeprecationWarning,
                        module=r"mani_skill\.")

_VULKAN_ERROR: str | None = None
_VULKAN_CHECKED = False


def vulkan_error() -> str | None:
    """None if SAPIEN finds a Vulkan device, else the reason (checked once: SAPIEN caches a failed lookup)."""
    global _VULKAN_ERROR, _VULKAN_CHECKED
    if not _VULKAN_CHECKED:
        _VULKAN_CHECKED = True
        try:
            import sapien

            sapien.render.get_device_summary()
        except Exception as e:  # RuntimeError("failed to find a rendering device"), vk::... errors
            _VULKAN_ERROR = f"{type(e).__name__}: {e}"
    return _VULKAN_ERROR


def resolve(task: str) -> tuple[str, str | None]:
    """(ManiSkill3 env id, control mode or None for the env's default) of a task name."""
    if task in TASKS:
        return TASKS[task]
    env_id = task.removeprefix("maniskill/")
    from mani_skill.utils.registration import REGISTERED_ENVS

    if env_id not in REGISTERED_ENVS:
        import difflib

        from .registry import UnknownTaskError

        close = difflib.get_close_matches(env_id, list(REGISTERED_ENVS), n=5, cutoff=0.6)
        hint = f" Did you mean: {', '.join('maniskill/' + c for c in close)}?" if close else ""
        raise UnknownTaskError(f"ManiSkill3 has no environment {env_id!r} (from task {task!r}).{hint}")
    return env_id, None


def missing_assets(env_id: str) -> list[str]:
    """Asset ids that ``env_id`` needs and that are not downloaded (ManiSkill's data source ids)."""
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    missing = []
    for asset_id in REGISTERED_ENVS[env_id].asset_download_ids or []:
        if asset_id in assets.DATA_GROUPS:
            ids = assets.expand_data_group_into_individual_data_source_ids(asset_id)
        else:
            ids = [asset_id]
        missing += [i for i in ids if not assets.is_data_source_downloaded(i)]
    return sorted(set(missing))


def _asset_paths(ids: list[str]) -> list[Path]:
    from mani_skill.utils import assets

    return [Path(assets.DATA_SOURCES[i].output_dir) / assets.DATA_SOURCES[i].target_path for i in ids]


def _download_error(env_id: str, ids: list[str], error: BaseException) -> RuntimeError:
    from mani_skill import ASSET_DIR

    shown = ", ".join(ids[:5]) + (f" and {len(ids) - 5} more" if len(ids) > 5 else "")
    return RuntimeError(
        f"ManiSkill3 task {env_id} needs asset downloads ({shown}) that are not in {ASSET_DIR}, and "
        f"downloading them failed ({type(error).__name__}: {error}). Are you offline? On a machine with "
        "internet access run "
        f"`python -m mani_skill.utils.download_asset {env_id}` and copy its ~/.maniskill/data folder to "
        f"{ASSET_DIR} (or set MS_ASSET_DIR=<dir> to make ManiSkill read <dir>/data)."
    )


class ManiSkillEnv(gym.Wrapper):
    """One ManiSkill3 env (num_envs=1) as a plain numpy Gymnasium env: observations (D,) float32 instead of
    batched torch (1, D), Python float rewards and bools, and ``info["success"]`` as a float. ``unwrapped`` is
    ManiSkill's own env.

    ``terminated`` is ManiSkill's failure flag only (success does not end an episode, see the module
    docstring); ManiSkill's own time limit is set to cover the whole episode and its ``truncated`` flag is not
    used.
    """

    def __init__(self, env_id: str, control_mode: str | None, render_size: int = RENDER_SIZE) -> None:
        kwargs: dict[str, Any] = dict(
            obs_mode="state",
            render_mode="rgb_array",
            human_render_camera_configs=dict(width=render_size, height=render_size),
            # "gpu" (ManiSkill's default) warns and falls back to the CPU renderer when there is no CUDA.
            render_backend="gpu" if torch.cuda.is_available() else "cpu",
            max_episode_steps=EPISODE_LENGTH * ACTION_REPEAT,
            # Unseeded resets then draw each episode's seed from ManiSkill's main RNG (seeded by the first
            # reset) instead of using the global torch RNG, which the agent also consumes: episodes are
            # reproducible.
            enhanced_determinism=True,
        )
        if control_mode is not None:
            kwargs["control_mode"] = control_mode
        super().__init__(gym.make(env_id, **kwargs))
        self.env_id = env_id
        base: Any = self.env.unwrapped  # ManiSkill's BaseEnv (untyped): single_*_space, evaluate()
        space = base.single_action_space
        obs_space = base.single_observation_space
        if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
            self.env.close()
            raise TypeError(f"ManiSkill3 env {env_id} has no flat state observation ({obs_space})")
        self.action_space = gym.spaces.Box(space.low, space.high, space.shape, np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, obs_space.shape, np.float32)
        # ManiSkill's BaseEnv resets once at construction, so evaluate() works here; it tells whether the task
        # has a failure state at all (and hence whether episodes can terminate).
        self.has_fail = "fail" in base.evaluate()

    @staticmethod
    def _np(x) -> np.ndarray:
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
        return np.asarray(x)

    def _obs(self, obs) -> np.ndarray:
        return self._np(obs).reshape(self.observation_space.shape).astype(np.float32)

    def _info(self, info: dict) -> dict:
        out = {}
        for key, value in info.items():
            v = self._np(value) if isinstance(value, torch.Tensor) else value
            out[key] = v.reshape(-1)[0].item() if isinstance(v, np.ndarray) and v.size == 1 else v
        out["success"] = float(out.get("success", 0.0))
        return out

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._obs(obs), self._info(info)

    def step(self, action):
        action = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(1, -1)
        obs, reward, _terminated, _truncated, info = self.env.step(action)
        info = self._info(info)
        terminated = bool(info.get("fail", False))
        return self._obs(obs), float(self._np(reward).reshape(-1)[0]), terminated, False, info

    # gymnasium annotates render() as returning an unbound TypeVar, which no concrete override can match.
    def render(self) -> np.ndarray:  # type: ignore[override]
        """RGB frame (384 x 384 x 3, uint8) of ManiSkill's human render camera."""
        frame = self._np(self.env.render())
        return np.ascontiguousarray(frame[0] if frame.ndim == 4 else frame)


def _build(env_id: str, control_mode: str | None) -> ManiSkillEnv:
    """Construct the env, letting ManiSkill download missing assets without its interactive prompt."""
    missing = missing_assets(env_id)
    if not missing:
        return ManiSkillEnv(env_id, control_mode)
    # Without this ManiSkill asks on stdin (EOFError in batch jobs) and calls exit() when declined.
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    existed = {p: p.exists() for p in _asset_paths(missing)}
    try:
        return ManiSkillEnv(env_id, control_mode)
    except (OSError, EOFError, SystemExit, RuntimeError, ValueError) as e:  # URLError is an OSError
        # ManiSkill creates the target folder before downloading; an empty one would count as "downloaded".
        for path, was_there in existed.items():
            if not was_there and path.is_dir() and not any(path.iterdir()):
                path.rmdir()
        if missing_assets(env_id):
            raise _download_error(env_id, missing, e) from e
        raise


def make(task: str, cfg: Config) -> tuple[gym.Env, EnvSpec]:
    """Build a ManiSkill3 task with the reference settings (action repeat 2, 100 agent steps, success at the
    final step), seeded with ``cfg.seed`` at the first reset. State observations only.

    Raises RuntimeError (with install instructions) when no Vulkan device is available, and when required
    assets are missing and cannot be downloaded.
    """
    require_state_obs(cfg, task, "ManiSkill")
    env_id, control_mode = resolve(task)
    reason = vulkan_error()
    if reason is not None:
        raise RuntimeError(
            f"cannot create ManiSkill3 task {task!r}: no Vulkan device ({reason}). {INSTALL_HINT}"
        )
    base = _build(env_id, control_mode)
    env: gym.Env = NormalizeActions(base)
    env = ActionRepeat(env, ACTION_REPEAT)
    env = SuccessInfo(env)
    env = gym.wrappers.TimeLimit(env, max_episode_steps=EPISODE_LENGTH)
    env = SeedOnFirstReset(env, cfg.seed)
    return env, EnvSpec.of(
        env, task, "maniskill", EPISODE_LENGTH,
        action_repeat=ACTION_REPEAT, can_terminate=base.has_fail, has_success=True,
    )
