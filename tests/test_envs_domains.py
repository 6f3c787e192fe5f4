"""Tests of the Meta-World, MyoSuite, ManiSkill3 and Gymnasium/custom adapters on the real simulators.

Each domain's tests skip cleanly when its extra is not installed (``pytest.importorskip``); the ManiSkill
tests that build environments also skip when SAPIEN finds no Vulkan device (see
scripts/install_vulkan_cpu.sh).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: headless rendering

import importlib
import urllib.error

import gymnasium as gym
import numpy as np
import pytest

from tdmpc2.config import parse_overrides
from tdmpc2.envs import MissingExtraError, UnknownTaskError, make_env, register
from tdmpc2.envs import registry as envs_registry
from tdmpc2.tasks import METAWORLD_TASKS, MYOSUITE_TASKS

# ManiSkill 3.0.1 + numpy 2: np.isnan on a torch tensor warns on every step (harmless).
pytestmark = pytest.mark.filterwarnings("ignore:__array_wrap__ must accept:DeprecationWarning")

# Observation sizes of the installed versions (metaworld 3.0.0, MyoSuite 3.0.0, mani-skill 3.0.1).
# Meta-World's 39/4 equal the paper's table; MyoSuite 3 and ManiSkill3 differ from the paper's MyoSuite 2 /
# ManiSkill2 numbers.
MYOSUITE_DIMS: dict[str, tuple[int, int]] = {
    "myo-reach": (115, 39), "myo-reach-hard": (115, 39), "myo-pose": (108, 39), "myo-pose-hard": (108, 39),
    "myo-obj-hold": (91, 39), "myo-obj-hold-hard": (91, 39), "myo-key-turn": (93, 39),
    "myo-key-turn-hard": (93, 39), "myo-pen-twirl": (83, 39), "myo-pen-twirl-hard": (83, 39),
}
MANISKILL_DIMS: dict[str, tuple[int, int]] = {
    "pick-cube": (42, 4), "lift-cube": (42, 4), "stack-cube": (48, 4),
}


def cfg_for(task: str, seed: int = 1, *extra: str):
    return parse_overrides([f"task={task}", f"seed={seed}", *extra])


def find_wrapper(env: gym.Env, cls: type) -> gym.Env:
    """The first wrapper (or base env) of type ``cls`` in the chain."""
    e = env
    while not isinstance(e, cls):
        if not isinstance(e, gym.Wrapper):
            raise LookupError(f"{cls.__name__} not in the wrapper chain")
        e = e.env
    return e


def run_episode(env: gym.Env, seed: int = 0, limit: int = 10_000):
    """Random actions until the episode ends; returns the list of (terminated, truncated, info)."""
    rng = np.random.default_rng(seed)
    env.reset()
    out = []
    for _ in range(limit):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        out.append((terminated, truncated, info))
        if terminated or truncated:
            break
    return out


# ------------------------------------------------------------------------------------------------------------
# Meta-World
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mw():
    pytest.importorskip("metaworld")
    return importlib.import_module("tdmpc2.envs.metaworld")


def _raw_metaworld(name: str, seed: int):
    """A metaworld env configured as the adapter documents, without any of our wrappers."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as GO

    env = GO[f"{name}-v3-goal-observable"](seed=seed)
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.seed(seed)
    return env


@pytest.mark.slow
def test_metaworld_mujoco4_patch(mw):
    """The reset_mocap_welds fix is installed at import, is needed on mujoco 4, and sets the weld data."""
    import mujoco
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    assert SawyerMocapBase.reset_mocap_welds is mw._reset_mocap_welds
    env = _raw_metaworld("reach", 0)  # constructing resets, which calls reset_mocap_welds
    welds = env.model.eq_type == mujoco.mjtEq.mjEQ_WELD
    assert welds.any()
    np.testing.assert_array_equal(env.model.eq_data[welds, :11], np.tile(mw._WELD_DATA, (welds.sum(), 1)))
    if env.model.eq_data.shape[1] > 11:  # mujoco >= 4: the original assignment cannot broadcast
        with pytest.raises(ValueError, match="broadcast"):
            SawyerMocapBase._tdmpc2_original_reset_mocap_welds(env)
    mw.apply_mujoco4_patch()  # idempotent
    assert SawyerMocapBase.reset_mocap_welds is mw._reset_mocap_welds
    env.close()


@pytest.mark.slow
def test_metaworld_all_tasks(mw):
    """All 50 tasks build, map to v3 names, and have the paper's dims (39, 4) and the reference settings."""
    assert len(METAWORLD_TASKS) == 50
    assert mw.env_name("mw-peg-insert-side") == "peg-insert-side-v3-goal-observable"
    for task in METAWORLD_TASKS:
        env, spec = make_env(cfg_for(task))
        obs, info = env.reset()
        assert obs.shape == (39,) and obs.dtype == np.float32, task
        assert info["success"] == 0.0
        obs, reward, _, _, info = env.step(np.zeros(4))
        assert obs.shape == (39,) and isinstance(reward, float) and isinstance(info["success"], float)
        assert (spec.domain, spec.obs_shape, spec.action_dim) == ("metaworld", (39,), 4)
        assert (spec.episode_length, spec.action_repeat) == (100, 2)
        assert (spec.can_terminate, spec.has_success) == (False, True)
        env.close()


@pytest.mark.slow
def test_metaworld_seeding_and_random_goals(mw):
    """Same seed: same first obs and goal sequence; a new goal each episode; another seed: other goals."""

    def goals(seed: int, episodes: int = 3) -> list[np.ndarray]:
        env, _ = make_env(cfg_for("mw-reach", seed))
        out = [env.reset()[0] for _ in range(episodes)]
        env.close()
        return out

    a, b, c = goals(3), goals(3), goals(4)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[0][36:39], a[1][36:39])  # goal re-sampled at reset (_freeze_rand_vec=False)
    assert not np.allclose(a[0][36:39], c[0][36:39])
    # reset(seed=...) reseeds (metaworld itself ignores it)
    env, _ = make_env(cfg_for("mw-reach", 9))
    first = env.reset(seed=3)[0]
    np.testing.assert_array_equal(first, a[0])
    env.close()


@pytest.mark.slow
def test_metaworld_action_repeat_matches_raw_env(mw):
    """Reset = raw reset + one discarded zero step; each agent step = 2 raw steps with summed reward; the
    episode is truncated (not terminated) at agent step 100."""
    seed = 5
    raw = _raw_metaworld("push", seed)
    raw_obs, _ = raw.reset()
    raw.step(np.zeros(4, dtype=np.float32))
    env, _ = make_env(cfg_for("mw-push", seed))
    obs, _ = env.reset()
    np.testing.assert_allclose(obs, raw_obs.astype(np.float32))
    rng = np.random.default_rng(0)
    for t in range(1, 101):
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        _, r1, *_ = raw.step(action)
        o2, r2, _, _, raw_info = raw.step(action)
        obs, reward, terminated, truncated, info = env.step(action)
        assert reward == pytest.approx(r1 + r2, rel=1e-6, abs=1e-9)
        np.testing.assert_allclose(obs, o2.astype(np.float32), rtol=1e-6)
        assert info["success"] == float(raw_info["success"])
        assert terminated is False
        assert truncated == (t == 100)
    env.close()
    raw.close()


@pytest.mark.slow
@pytest.mark.parametrize("odd", [True, False])
def test_metaworld_success_is_flag_at_final_inner_step(mw, monkeypatch, odd):
    """With success faked on every other simulator step, the agent step reports the 2nd inner step's flag."""
    env, _ = make_env(cfg_for("mw-reach"))
    base = env.unwrapped
    original = base.evaluate_state

    def fake(obs, action):
        reward, info = original(obs, action)
        # after reset + the zero step, curr_path_length is 1; agent step k covers inner steps 2k and 2k+1
        return reward, {**info, "success": float((base.curr_path_length % 2 == 1) == odd)}

    monkeypatch.setattr(base, "evaluate_state", fake)
    env.reset()
    for _ in range(3):
        *_, info = env.step(np.zeros(4))
        assert info["success"] == (1.0 if odd else 0.0)
    env.close()


@pytest.mark.slow
def test_metaworld_render(mw):
    """render(): corner2 moved to [0.75, 0.075, 0.7]; the upside-down camera image is flipped vertically."""
    env, _ = make_env(cfg_for("mw-reach"))
    env.reset()
    base = find_wrapper(env, mw.MetaWorldEnv)
    model = env.unwrapped.model
    np.testing.assert_allclose(model.cam_pos[model.camera("corner2").id], [0.75, 0.075, 0.7])
    frame = env.render()
    assert frame.shape == (384, 384, 3) and frame.dtype == np.uint8 and frame.std() > 5
    small = base.render(64)
    renderer = base._renderer
    renderer.update_scene(env.unwrapped.data, camera="corner2")
    np.testing.assert_array_equal(small, renderer.render()[::-1])
    env.close()


# ------------------------------------------------------------------------------------------------------------
# MyoSuite
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def myo():
    pytest.importorskip("myosuite")
    return importlib.import_module("tdmpc2.envs.myosuite")


@pytest.mark.slow
def test_myosuite_all_tasks(myo):
    """The 10 tasks build with MyoSuite 3's dims and the reference settings (no repeat, 100 steps)."""
    assert set(MYOSUITE_TASKS) == set(myo.TASKS) == set(MYOSUITE_DIMS)
    for task in MYOSUITE_TASKS:
        env, spec = make_env(cfg_for(task))
        obs, _ = env.reset()
        obs, reward, _, _, info = env.step(np.zeros(spec.action_dim))
        assert obs.dtype == np.float32 and isinstance(reward, float) and isinstance(info["success"], float)
        assert (spec.obs_shape[0], spec.action_dim) == MYOSUITE_DIMS[task], task
        assert (spec.domain, spec.episode_length, spec.action_repeat) == ("myosuite", 100, 1)
        assert (spec.can_terminate, spec.has_success) == (False, True)
        env.close()


@pytest.mark.slow
def test_myosuite_seeding(myo):
    """Same seed: same first obs (also of the 2nd episode); another seed: another random target."""

    def first_obs(seed: int):
        env, _ = make_env(cfg_for("myo-reach-hard", seed))
        out = [env.reset()[0], env.reset()[0]]
        env.close()
        return out

    a, b, c = first_obs(2), first_obs(2), first_obs(3)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[0], c[0])


@pytest.mark.slow
def test_myosuite_time_limit_ignores_env_done_and_success_is_solved(myo):
    """myo-pen-twirl's own horizon is 50 steps and it may terminate: both are ignored, the episode runs 100
    agent steps and ends truncated; success equals MyoSuite's ``solved`` at each step."""
    env, _ = make_env(cfg_for("myo-pen-twirl"))
    steps = run_episode(env)
    assert len(steps) == 100
    assert all(term is False for term, _, _ in steps)
    assert [trunc for _, trunc, _ in steps] == [False] * 99 + [True]
    for _, _, info in steps:
        assert info["success"] == float(info["solved"])
    env.close()


@pytest.mark.slow
def test_myosuite_render(myo):
    """render(): hand_side_inter camera through mujoco.Renderer on env.unwrapped.model/data."""
    env, _ = make_env(cfg_for("myo-key-turn"))
    env.reset()
    frame = find_wrapper(env, myo.MyoSuiteEnv).render(64)
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


# ------------------------------------------------------------------------------------------------------------
# ManiSkill3
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ms_module():
    pytest.importorskip("mani_skill")
    return importlib.import_module("tdmpc2.envs.maniskill")


@pytest.fixture(scope="module")
def ms(ms_module):
    reason = ms_module.vulkan_error()
    if reason is not None:
        pytest.skip(f"no Vulkan device for SAPIEN ({reason}); see scripts/install_vulkan_cpu.sh")
    return ms_module


def _raw_maniskill(env_id: str, control_mode: str):
    return gym.make(env_id, obs_mode="state", control_mode=control_mode, render_backend="cpu")


@pytest.mark.slow
def test_maniskill_dims_and_spec(ms):
    """pick-cube / lift-cube / stack-cube: numpy (D,) float32 obs, [-1, 1] actions, reference settings."""
    for task, (obs_dim, act_dim) in MANISKILL_DIMS.items():
        env, spec = make_env(cfg_for(task))
        obs, info = env.reset()
        assert isinstance(obs, np.ndarray) and obs.shape == (obs_dim,) and obs.dtype == np.float32
        obs, reward, terminated, truncated, info = env.step(np.zeros(act_dim))
        assert isinstance(reward, float) and isinstance(info["success"], float)
        assert isinstance(terminated, bool) and isinstance(truncated, bool)
        assert (spec.domain, spec.obs_shape, spec.action_dim) == ("maniskill", (obs_dim,), act_dim)
        assert (spec.episode_length, spec.action_repeat) == (100, 2)
        assert (spec.can_terminate, spec.has_success) == (False, True)
        assert env.unwrapped.control_mode == "pd_ee_delta_pos"
        assert env.unwrapped.spec.id == ("PickCube-v1" if task != "stack-cube" else "StackCube-v1")
        env.close()


@pytest.mark.slow
def test_maniskill_any_env_id_and_unknown(ms):
    """maniskill/<EnvId> builds any registered env with its default control mode; a typo gets suggestions."""
    env, spec = make_env(cfg_for("maniskill/PushCube-v1"))
    assert spec.obs_shape == (35,) and spec.action_dim == 8  # default control mode pd_joint_delta_pos
    env.close()
    with pytest.raises(UnknownTaskError, match="maniskill/PushCube-v1"):
        make_env(cfg_for("maniskill/PushCub-v1"))


@pytest.mark.slow
def test_maniskill_seeding_and_action_repeat(ms):
    """First reset uses cfg.seed (same as the raw env's reset(seed)); later episodes are reproducible too;
    each agent step = 2 raw steps with summed reward; truncated (not terminated) at agent step 100."""
    seed = 7
    raw = _raw_maniskill("PickCube-v1", "pd_ee_delta_pos")
    raw_obs, _ = raw.reset(seed=seed)
    env, _ = make_env(cfg_for("pick-cube", seed))
    obs, _ = env.reset()
    np.testing.assert_allclose(obs, raw_obs.numpy()[0], rtol=1e-6, atol=1e-6)
    rng = np.random.default_rng(0)
    for t in range(1, 101):
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        _, r1, *_ = raw.step(action)
        o2, r2, _, _, raw_info = raw.step(action)
        obs, reward, terminated, truncated, info = env.step(action)
        assert reward == pytest.approx(float(r1[0] + r2[0]), rel=1e-5, abs=1e-6)
        np.testing.assert_allclose(obs, o2.numpy()[0], rtol=1e-5, atol=1e-5)
        assert info["success"] == float(raw_info["success"][0])
        assert terminated is False and truncated == (t == 100)
    second = env.reset()[0]
    raw.close()
    env.close()
    env2, _ = make_env(cfg_for("pick-cube", seed))
    env2.reset()
    np.testing.assert_array_equal(env2.reset()[0], second)
    env3, _ = make_env(cfg_for("pick-cube", seed + 1))
    assert not np.allclose(env3.reset()[0], obs)
    env2.close()
    env3.close()


@pytest.mark.slow
def test_maniskill_success_final_step_no_termination_fail_terminates(ms, monkeypatch):
    """Success is the flag at the 2nd inner step and does not terminate; a failure flag terminates."""
    torch = pytest.importorskip("torch")
    env, _ = make_env(cfg_for("pick-cube"))
    base = env.unwrapped
    original = base.evaluate
    mode = {"fail": False}

    def fake():
        info = original()
        odd = bool(base.elapsed_steps[0] % 2 == 1)  # agent step k covers inner steps 2k-1 and 2k
        info["success"] = torch.tensor([not odd])
        if mode["fail"]:
            info["fail"] = torch.tensor([True])
        return info

    monkeypatch.setattr(base, "evaluate", fake)
    env.reset()
    for _ in range(3):
        _, _, terminated, truncated, info = env.step(np.zeros(4))
        assert info["success"] == 1.0 and terminated is False and truncated is False
    mode["fail"] = True
    before = int(base.elapsed_steps[0])
    _, _, terminated, _, _ = env.step(np.zeros(4))
    assert terminated is True
    assert int(base.elapsed_steps[0]) == before + 1  # action repeat stops at the terminal inner step
    env.close()


@pytest.mark.slow
def test_maniskill_asset_download_error_is_clear(ms, monkeypatch):
    """pick-ycb without its assets and without network: a RuntimeError that says to download them."""
    if not ms.missing_assets("PickSingleYCB-v1"):
        pytest.skip("YCB assets are installed on this machine")
    from mani_skill.utils import download_asset

    def offline(*args, **kwargs):
        raise urllib.error.URLError("[Errno -2] Name or service not known")

    monkeypatch.setattr(download_asset, "download", offline)
    monkeypatch.delenv("MS_SKIP_ASSET_DOWNLOAD_PROMPT", raising=False)
    with pytest.raises(RuntimeError, match=r"(?s)asset downloads \(ycb\).*download_asset PickSingleYCB-v1"):
        make_env(cfg_for("pick-ycb"))
    assert os.environ["MS_SKIP_ASSET_DOWNLOAD_PROMPT"] == "1"  # no interactive prompt


@pytest.mark.slow
def test_maniskill_no_vulkan_is_clear_error(ms_module, monkeypatch):
    """Without a Vulkan device make_env raises a RuntimeError pointing to install_vulkan_cpu.sh."""
    monkeypatch.setattr(ms_module, "vulkan_error", lambda: "RuntimeError: failed to find a rendering device")
    with pytest.raises(RuntimeError, match=r"(?s)no Vulkan device.*install_vulkan_cpu\.sh"):
        make_env(cfg_for("pick-cube"))


@pytest.mark.slow
def test_maniskill_configure_vulkan_uses_private_folder(ms_module, monkeypatch, tmp_path):
    """With VK_ICD_FILENAMES unset and the install script's folder present, the adapter points Vulkan at it;
    a user's own VK_ICD_FILENAMES is left alone."""
    lib = tmp_path / "root" / "usr" / "lib" / "x86_64-linux-gnu"
    lib.mkdir(parents=True)
    (tmp_path / "lvp_icd_local.json").write_text("{}")
    monkeypatch.setenv("TDMPC2_VULKAN_DIR", str(tmp_path))
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    monkeypatch.delenv("VK_DRIVER_FILES", raising=False)
    monkeypatch.setenv("LD_LIBRARY_PATH", "/opt/other")
    assert ms_module.configure_vulkan() is True
    assert os.environ["VK_ICD_FILENAMES"] == str(tmp_path / "lvp_icd_local.json")
    assert os.environ["LD_LIBRARY_PATH"] == f"{lib}:/opt/other"
    monkeypatch.setenv("VK_ICD_FILENAMES", "/mine.json")
    assert ms_module.configure_vulkan() is False
    assert os.environ["VK_ICD_FILENAMES"] == "/mine.json"


# ------------------------------------------------------------------------------------------------------------
# Gymnasium and custom environments
# ------------------------------------------------------------------------------------------------------------


class ToyEnv(gym.Env):
    """1-D toy: obs = [steps taken, last action]; reward = action; asymmetric action bounds [0, 10]."""

    def __init__(self, seed: int | None = None, terminate_at: int | None = None) -> None:
        self.seed_given = seed
        self.terminate_at = terminate_at
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(0.0, 10.0, (1,), np.float64)
        self.t = 0
        self.last_action = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0, self.np_random.uniform()]), {}

    def step(self, action):
        self.t += 1
        self.last_action = np.asarray(action).copy()
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        return np.array([self.t, float(action[0])]), float(action[0]), terminated, False, {}


def make_toy(seed: int) -> gym.Env:
    """Entry point used as ``test_envs_domains:make_toy``."""
    return ToyEnv(seed=seed)


def make_toy_no_seed() -> gym.Env:
    return ToyEnv(terminate_at=3)


def test_gym_pendulum_rescaling_and_spec():
    """gym/Pendulum-v1: agent actions in [-1, 1] map linearly to [-2, 2]; matches the raw env exactly."""
    env, spec = make_env(cfg_for("gym/Pendulum-v1", 4))
    assert (spec.domain, spec.obs_shape, spec.action_dim) == ("gym", (3,), 1)
    assert (spec.episode_length, spec.action_repeat, spec.can_terminate) == (200, 1, True)
    assert env.action_space.low.tolist() == [-1.0] and env.action_space.high.tolist() == [1.0]
    from tdmpc2.envs.wrappers import NormalizeActions

    norm = find_wrapper(env, NormalizeActions)
    for a, expected in [(-1.0, -2.0), (0.0, 0.0), (0.5, 1.0), (1.0, 2.0), (3.0, 2.0)]:
        assert norm.action(np.array([a]))[0] == pytest.approx(expected)
    raw = gym.make("Pendulum-v1")
    raw_obs, _ = raw.reset(seed=4)
    obs, _ = env.reset()  # first reset uses cfg.seed
    np.testing.assert_allclose(obs, raw_obs)
    for a in (0.5, -0.25, 1.0):
        r_obs, r_rew, *_ = raw.step(np.array([2.0 * a], dtype=np.float32))
        obs, reward, *_ = env.step(np.array([a]))
        np.testing.assert_allclose(obs, r_obs, rtol=1e-6)
        assert reward == pytest.approx(r_rew, rel=1e-6)
    steps = run_episode(env)
    assert len(steps) == 200 and steps[-1][:2] == (False, True)
    env.close()


def test_gym_seeding():
    """Same seed: same first obs; another seed: another first obs."""
    first = [make_env(cfg_for("gym/Pendulum-v1", s))[0].reset()[0] for s in (1, 1, 2)]
    np.testing.assert_array_equal(first[0], first[1])
    assert not np.allclose(first[0], first[2])


def test_gym_mujoco_terminated_and_truncated_apart():
    """gym/Hopper-v5 falls over under random actions: terminated=True, truncated=False; limit 1000."""
    pytest.importorskip("mujoco")
    env, spec = make_env(cfg_for("gym/Hopper-v5"))
    assert (spec.obs_shape, spec.action_dim, spec.episode_length) == ((11,), 3, 1000)
    steps = run_episode(env)
    assert len(steps) < 1000 and steps[-1][:2] == (True, False)
    env.close()


def test_gym_errors():
    """Discrete actions and unknown ids give clear errors."""
    with pytest.raises(TypeError, match="Box"):
        make_env(cfg_for("gym/CartPole-v1"))
    with pytest.raises(UnknownTaskError, match="gym/Pendulum-v1"):
        make_env(cfg_for("gym/Pendulm-v1"))


def test_custom_entry_point():
    """task=test_envs_domains:make_toy imports the factory, passes the seed, rescales to [0, 10]."""
    env, spec = make_env(cfg_for(f"{__name__}:make_toy", 11))
    toy = env.unwrapped
    assert isinstance(toy, ToyEnv) and toy.seed_given == 11
    assert (spec.domain, spec.obs_shape, spec.action_dim, spec.episode_length) == ("custom", (2,), 1, 1000)
    assert spec.can_terminate is True
    obs, _ = env.reset()
    assert obs.dtype == np.float32
    for a, expected in [(-1.0, 0.0), (0.0, 5.0), (1.0, 10.0)]:
        _, reward, *_ = env.step(np.array([a]))
        assert toy.last_action[0] == pytest.approx(expected) and reward == pytest.approx(expected)
    env.close()
    with pytest.raises(UnknownTaskError, match="no attribute"):
        make_env(cfg_for(f"{__name__}:no_such_factory"))


def test_custom_register(monkeypatch):
    """register(name, factory, max_episode_steps=5): truncated at 5; terminations kept apart from it."""
    monkeypatch.setattr(envs_registry, "CUSTOM", dict(envs_registry.CUSTOM))
    register("toy-five", make_toy, max_episode_steps=5)
    register("toy-terminates", make_toy_no_seed)  # no seed keyword: called without arguments
    register("not-an-env", lambda: object())
    env, spec = make_env(cfg_for("toy-five"))
    assert spec.episode_length == 5
    steps = run_episode(env)
    assert [s[:2] for s in steps] == [(False, False)] * 4 + [(False, True)]
    env, spec = make_env(cfg_for("toy-terminates"))
    steps = run_episode(env)
    assert len(steps) == 3 and steps[-1][:2] == (True, False) and spec.episode_length == 1000
    with pytest.raises(TypeError, match=r"not a gymnasium\.Env"):
        make_env(cfg_for("not-an-env"))


# ------------------------------------------------------------------------------------------------------------
# Errors shared by all domains
# ------------------------------------------------------------------------------------------------------------


def test_unknown_task_suggestion():
    with pytest.raises(UnknownTaskError, match="Did you mean: mw-reach"):
        make_env(cfg_for("mw-rech"))


@pytest.mark.parametrize(
    ("task", "package"),
    [
        ("gym/Pendulum-v1", None), ("mw-reach", "metaworld"), ("myo-reach", "myosuite"),
        ("pick-cube", "mani_skill"),
    ],
)
def test_rgb_only_for_dmcontrol(task, package):
    if package is not None:
        pytest.importorskip(package)
    with pytest.raises(ValueError, match="DMControl"):
        make_env(cfg_for(task, 1, "obs=rgb"))


@pytest.mark.parametrize(
    ("task", "package", "extra"),
    [("mw-reach", "metaworld", "metaworld"), ("myo-reach", "myosuite", "myosuite"),
     ("pick-cube", "mani_skill", "maniskill")],
)
def test_missing_extra_names_pip_install(monkeypatch, task, package, extra):
    """Simulate an uninstalled simulator: the error names the pip extra."""
    real = importlib.import_module

    def fake(name, *args, **kwargs):
        if name == package or name.startswith(package + "."):
            raise ImportError(f"No module named {name!r}")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(importlib, "import_module", fake)
    with pytest.raises(MissingExtraError, match=rf"pip install 'tdmpc2\[{extra}\]'"):
        make_env(cfg_for(task))
