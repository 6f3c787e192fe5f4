"""Tests for the 11 custom DMControl tasks in `tdmpc2.envs.dmc_tasks`."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("dm_control")

from dm_control import suite

from tdmpc2.envs import dmc_tasks

# (observation dim, action dim) from the paper's DMControl task table.
PAPER_DIMS: dict[str, tuple[int, int]] = {
    "cheetah-jump": (17, 6),
    "cheetah-run-back": (17, 6),
    "cheetah-run-backwards": (17, 6),
    "cheetah-run-front": (17, 6),
    "cup-spin": (8, 2),
    "hopper-hop-backwards": (15, 4),
    "pendulum-spin": (3, 1),
    "reacher-three-easy": (8, 3),
    "reacher-three-hard": (8, 3),
    "walker-run-backwards": (24, 6),
    "walker-walk-backwards": (24, 6),
}

# An upstream task of the same domain, whose timesteps the custom task must share.
UPSTREAM = {
    "cheetah": ("cheetah", "run"),
    "cup": ("ball_in_cup", "catch"),
    "hopper": ("hopper", "hop"),
    "pendulum": ("pendulum", "swingup"),
    "reacher": ("reacher", "easy"),
    "walker": ("walker", "walk"),
}

ALL = sorted(PAPER_DIMS)


def _flat(observation: dict) -> np.ndarray:
    """Flatten an observation dict in dict order, as the core DMC adapter does."""
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in observation.values()])


def _random_actions(env, n: int, seed: int) -> list[np.ndarray]:
    spec = env.action_spec()
    rng = np.random.default_rng(seed)
    return [rng.uniform(spec.minimum, spec.maximum).astype(spec.dtype) for _ in range(n)]


def _reward_at(env, qpos: dict[str, float] | None = None, qvel: dict[str, float] | None = None) -> float:
    """Reset `env`, put the physics in a zero state plus the given named joint values, return the reward."""
    env.reset()
    physics = env.physics
    with physics.reset_context():  # runs mj_forward on exit, so sensors and positions are current
        physics.data.qpos[:] = physics.model.qpos0
        physics.data.qvel[:] = 0
        for name, value in (qpos or {}).items():
            physics.named.data.qpos[name] = value
        for name, value in (qvel or {}).items():
            physics.named.data.qvel[name] = value
    return env.task.get_reward(physics)


def test_task_names() -> None:
    assert frozenset(PAPER_DIMS) == dmc_tasks.TASKS


def test_unknown_name_raises_key_error_listing_valid_names() -> None:
    with pytest.raises(KeyError, match="cheetah-run-backwards"):
        dmc_tasks.load("cheetah-fly")


@pytest.mark.parametrize("name", ALL)
def test_dims_match_paper(name: str) -> None:
    env = dmc_tasks.load(name, seed=0)
    obs_dim, act_dim = PAPER_DIMS[name]
    assert sum(int(np.prod(s.shape)) for s in env.observation_spec().values()) == obs_dim
    assert _flat(env.reset().observation).shape == (obs_dim,)
    spec = env.action_spec()
    assert spec.shape == (act_dim,)
    np.testing.assert_array_equal(spec.minimum, -1.0)
    np.testing.assert_array_equal(spec.maximum, 1.0)


@pytest.mark.parametrize("name", ALL)
def test_timesteps_match_upstream(name: str) -> None:
    env = dmc_tasks.load(name, seed=0)
    upstream = suite.load(*UPSTREAM[name.split("-")[0]])
    assert env.physics.timestep() == pytest.approx(upstream.physics.timestep())
    assert env.control_timestep() == pytest.approx(upstream.control_timestep())


@pytest.mark.parametrize("name", ALL)
def test_full_episode_is_1000_steps_with_rewards_in_unit_interval(name: str) -> None:
    env = dmc_tasks.load(name, seed=0)
    ts = env.reset()
    assert ts.first()
    steps = 0
    for action in _random_actions(env, 1000, seed=1):
        ts = env.step(action)
        steps += 1
        assert 0.0 <= ts.reward <= 1.0
        assert np.all(np.isfinite(_flat(ts.observation)))
        if ts.last():
            break
    assert ts.last()
    assert steps == 1000


@pytest.mark.parametrize("name", ALL)
def test_seeding(name: str) -> None:
    env_a, env_b, env_c = (dmc_tasks.load(name, seed=s) for s in (0, 0, 1))
    obs_a, obs_b, obs_c = (_flat(e.reset().observation) for e in (env_a, env_b, env_c))
    np.testing.assert_array_equal(obs_a, obs_b)
    assert not np.array_equal(obs_a, obs_c)
    for action in _random_actions(env_a, 10, seed=2):
        np.testing.assert_array_equal(
            _flat(env_a.step(action).observation), _flat(env_b.step(action).observation)
        )


def test_xml_differences() -> None:
    cheetah = dmc_tasks.load("cheetah-run-backwards").physics
    np.testing.assert_allclose(cheetah.named.model.geom_size["ground"], [200, 0.8, 0.5])
    assert "torso_subtreelinvel" in cheetah.named.data.sensordata.axes.row.names
    walker = dmc_tasks.load("walker-walk-backwards").physics
    assert walker.named.model.geom_size["floor", 0] == 500
    hopper = dmc_tasks.load("hopper-hop-backwards").physics
    np.testing.assert_allclose(hopper.named.model.geom_size["floor"], [50, 1, 0.2])
    assert "torso_subtreelinvel" in hopper.named.data.sensordata.axes.row.names
    pendulum = dmc_tasks.load("pendulum-spin").physics
    np.testing.assert_allclose(pendulum.named.model.geom_size["floor", :2], [2, 2])


def test_cheetah_run_backwards_reward() -> None:
    env = dmc_tasks.load("cheetah-run-backwards", seed=0)
    assert _reward_at(env, qvel={"rootx": -9.0}) == pytest.approx(1.0)
    assert _reward_at(env, qvel={"rootx": -8.0}) == pytest.approx(1.0)
    assert _reward_at(env, qvel={"rootx": -4.0}) == pytest.approx(0.5)
    assert _reward_at(env, qvel={"rootx": 3.0}) == pytest.approx(0.0)


def test_cheetah_run_front_and_back_reward_the_raised_foot() -> None:
    front = dmc_tasks.load("cheetah-run-front", seed=0)
    back = dmc_tasks.load("cheetah-run-back", seed=0)
    # Lift the torso to 1.5 m and pitch it nose-down so that the back foot is high, the front one low.
    pose = {"rootz": 0.8, "rooty": 0.8}
    assert _reward_at(front, qpos=pose, qvel={"rootx": 6.0}) == pytest.approx(1.0)
    z = front.physics.named.data.xpos
    assert z["bfoot", "z"] > 1.2 > z["ffoot", "z"]
    assert _reward_at(front, qpos=pose, qvel={"rootx": 0.0}) == pytest.approx(1 / 6)
    assert _reward_at(back, qpos=pose, qvel={"rootx": 6.0}) < 0.9
    # Nose-up pitch: now running on the hind legs is rewarded.
    pose, run = {"rootz": 0.8, "rooty": -0.8}, {"rootx": 6.0}
    assert _reward_at(back, qpos=pose, qvel=run) > _reward_at(front, qpos=pose, qvel=run)


def test_cheetah_jump_reward() -> None:
    env = dmc_tasks.load("cheetah-jump", seed=0)
    airborne = {"rootz": 1.5}  # torso and both feet well above 1.2 m
    assert _reward_at(env, qpos=airborne) == pytest.approx(1.0)
    assert _reward_at(env, qpos=airborne, qvel={"rootx": 2.0}) == pytest.approx(5 / 6)
    # Resting on the ground only earns (about) the 1/6 in-place share.
    assert _reward_at(env) < 0.25


def test_walker_backwards_rewards() -> None:
    for name, speed in (("walker-walk-backwards", 1.0), ("walker-run-backwards", 8.0)):
        env = dmc_tasks.load(name, seed=0)
        # The zero pose is upright with the torso at 1.3 m, so the stand term is 1.
        assert _reward_at(env, qvel={"rootx": -speed}) == pytest.approx(1.0)
        assert _reward_at(env, qvel={"rootx": -speed / 2}) == pytest.approx((5 * 0.5 + 1) / 6)
        assert _reward_at(env, qvel={"rootx": speed}) == pytest.approx(1 / 6)


def test_hopper_hop_backwards_reward() -> None:
    env = dmc_tasks.load("hopper-hop-backwards", seed=0)
    assert _reward_at(env, qvel={"rootx": -1.0}) == pytest.approx(1.0)
    assert _reward_at(env, qvel={"rootx": -0.5}) == pytest.approx(0.5)
    assert _reward_at(env, qvel={"rootx": 1.0}) == pytest.approx(0.0)
    # Not standing (torso below 0.6 m above the foot): the indicator zeroes the reward.
    assert _reward_at(env, qpos={"rooty": np.pi / 2}, qvel={"rootx": -1.0}) == pytest.approx(0.0)


def test_pendulum_spin_reward() -> None:
    env = dmc_tasks.load("pendulum-spin", seed=0)
    assert _reward_at(env, qvel={"hinge": 9.0}) == pytest.approx(1.0)
    assert _reward_at(env, qvel={"hinge": -12.0}) == pytest.approx(1.0)
    assert _reward_at(env, qvel={"hinge": 4.5}) == pytest.approx(0.5)
    assert _reward_at(env, qvel={"hinge": 0.0}) == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("name", "target_radius"), [("reacher-three-easy", 0.05), ("reacher-three-hard", 0.015)]
)
def test_reacher_three_model_and_sparse_reward(name: str, target_radius: float) -> None:
    env = dmc_tasks.load(name, seed=0)
    env.reset()
    physics = env.physics
    model = physics.named.model
    assert physics.model.njnt == 3 and physics.model.nu == 3
    np.testing.assert_allclose(model.actuator_gear[:, 0], 0.05)
    for body in ("arm1", "hand", "finger"):  # three 0.09 m links
        np.testing.assert_allclose(model.body_pos[body], [0.09, 0, 0])
    assert model.geom_size["target", 0] == pytest.approx(target_radius)
    assert model.geom_size["finger", 0] == pytest.approx(0.01)

    finger = physics.named.data.geom_xpos["finger", :2].copy()
    direction = np.array([1.0, 0.0])
    touching = target_radius + 0.01  # target radius + finger radius
    for offset, expected in ((0.0, 1.0), (touching - 1e-3, 1.0), (touching + 1e-3, 0.0)):
        model.geom_pos["target", :2] = finger + offset * direction
        physics.forward()
        assert env.task.get_reward(physics) == expected


def test_reacher_three_target_initialization() -> None:
    env = dmc_tasks.load("reacher-three-easy", seed=0)
    for _ in range(20):
        env.reset()
        radius = np.linalg.norm(env.physics.named.model.geom_pos["target", :2])
        assert 0.05 <= radius <= 0.20


def test_cup_spin_initialization_and_reward() -> None:
    env = dmc_tasks.load("cup-spin", seed=0)
    physics = env.physics
    inside = []
    for _ in range(60):
        env.reset()
        assert physics.data.ncon == 0  # resampled until contact-free
        inside.append(physics.in_target())
    assert 0.7 <= np.mean(inside) < 1.0  # nominally 0.9

    # Ball resting in the cup but moving fast: still zero, the ball must be outside.
    while True:
        env.reset()
        if physics.in_target():
            break
    # (Not `reset_context`, which would first reset the ball out of the cup.)
    physics.named.data.qvel["ball_x"] = 10.0
    physics.forward()
    assert env.task.get_reward(physics) == 0.0
    # Ball hanging below the cup at the full string length, moving fast: velocity term saturates.
    with physics.reset_context():
        physics.named.data.qpos["ball_x"] = 0.0
        physics.named.data.qpos["ball_z"] = 0.0
        physics.named.data.qvel["ball_x"] = 6.0
        physics.named.data.qvel["ball_z"] = -3.0
    assert not physics.in_target()
    reward = env.task.get_reward(physics)
    assert 2 / 3 < reward < 1.0
