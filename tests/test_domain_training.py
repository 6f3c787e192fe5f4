"""Short real training runs on every non-DMControl domain: Meta-World, MyoSuite, ManiSkill3, Gymnasium (a
time-limited and an episodic task) and a user environment given to :func:`tdmpc2.envs.register`.

Each run uses the tiny architecture of ``tiny_overrides()`` and a few hundred agent steps, and checks that
gradient updates ran and changed the weights, that ``eval.csv`` logs environment frames
(``step = agent_step * action_repeat``) and, for the domains with a success notion, that ``episode_success`` is
a rate in [0, 1]. A domain whose extra is not installed is skipped; ManiSkill also skips without a Vulkan device.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: headless rendering

import csv
import importlib
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from tdmpc2.config import parse_overrides
from tdmpc2.envs import register
from tdmpc2.envs import registry as envs_registry
from tdmpc2.runs import TrainResult
from tdmpc2.trainer import OnlineTrainer

from .conftest import tiny_overrides

# slow: every test here trains on a real simulator (Meta-World, MyoSuite, ManiSkill, Gymnasium MuJoCo, a user
# env). ManiSkill 3.0.1 + numpy 2: np.isnan on a torch tensor warns on every step (harmless).
pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore:__array_wrap__ must accept:DeprecationWarning")]

# Parameters that every component of the world model and the policy has; an update must move all of them.
TRAINED_KEYS = {"encoder.0.weight", "dynamics.0.weight", "reward.2.weight", "Qs.layers.2.weight", "pi_net.2.weight"}


def rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def train_smoke(tmp_path: Path, task: str, steps: int, seed_steps: int, eval_freq: int, *extra: str):
    """Train ``task`` for ``steps`` agent steps and check what every domain must satisfy.

    Returns (trainer, result, eval rows, train rows).
    """
    cfg = parse_overrides([*tiny_overrides(), f"task={task}", f"steps={steps}", f"seed_steps={seed_steps}",
                           f"eval_freq={eval_freq}", "eval_episodes=1", f"work_dir={tmp_path}", *extra])
    trainer = OnlineTrainer(cfg)
    initial = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    assert isinstance(result, TrainResult) and not result.interrupted
    assert result.step == steps and result.episodes > 0
    assert result.num_updates > 0
    final = result.agent.model.state_dict()
    changed = {k for k in initial if not torch.equal(initial[k], final[k])}
    assert changed >= TRAINED_KEYS, f"not updated: {sorted(TRAINED_KEYS - changed)}"
    assert all(torch.isfinite(v).all() for v in final.values() if v.is_floating_point())

    evals = rows(tmp_path / "eval.csv")
    assert evals and int(evals[0]["agent_step"]) == 0
    repeat = trainer.spec.action_repeat
    for r in evals:
        assert int(r["step"]) == int(r["agent_step"]) * repeat  # environment frames
        assert np.isfinite(float(r["episode_reward"]))
    agent_steps = [int(r["agent_step"]) for r in evals]
    assert agent_steps == sorted(agent_steps) and agent_steps[-1] <= steps
    train_rows = rows(tmp_path / "train.csv")
    assert len(train_rows) == result.episodes
    assert int(float(train_rows[-1]["num_updates"])) <= result.num_updates
    return trainer, result, evals, train_rows


def check_success_rates(evals: list[dict], train_rows: list[dict]) -> None:
    for r in [*evals, *train_rows]:
        assert 0.0 <= float(r["episode_success"]) <= 1.0


def check_fixed_length_run(trainer, result: TrainResult, evals: list[dict], steps: int, seed_steps: int) -> None:
    """For 100-step episodes without termination: evals at 0 and ``steps``; ``seed_steps`` updates at once once
    the first episode is stored, then one per agent step."""
    assert trainer.spec.episode_length == 100 and not trainer.spec.can_terminate
    assert [int(r["agent_step"]) for r in evals] == [0, steps]
    assert [float(r["episode_length"]) for r in evals] == [100.0, 100.0]
    assert result.num_updates == seed_steps + (steps - seed_steps)
    assert result.episodes == steps // 100
    assert not trainer.agent.episodic and trainer.agent.model.termination is None


def test_metaworld_training(tmp_path):
    """mw-reach: 200 agent steps (400 frames, action repeat 2)."""
    pytest.importorskip("metaworld")
    trainer, result, evals, train_rows = train_smoke(tmp_path, "mw-reach", 200, 100, 200)
    assert (trainer.spec.domain, trainer.spec.action_repeat, trainer.spec.has_success) == ("metaworld", 2, True)
    check_fixed_length_run(trainer, result, evals, 200, 100)
    assert [int(r["step"]) for r in evals] == [0, 400]
    check_success_rates(evals, train_rows)


def test_myosuite_training(tmp_path):
    """myo-reach: 200 agent steps (no action repeat), 39 muscle activations."""
    pytest.importorskip("myosuite")
    trainer, result, evals, train_rows = train_smoke(tmp_path, "myo-reach", 200, 100, 200)
    assert (trainer.spec.domain, trainer.spec.action_repeat, trainer.spec.has_success) == ("myosuite", 1, True)
    check_fixed_length_run(trainer, result, evals, 200, 100)
    assert [int(r["step"]) for r in evals] == [0, 200]
    check_success_rates(evals, train_rows)


@pytest.fixture(scope="module")
def maniskill_ready():
    pytest.importorskip("mani_skill")
    adapter = importlib.import_module("tdmpc2.envs.maniskill")
    reason = adapter.vulkan_error()
    if reason is not None:
        pytest.skip(f"no Vulkan device for SAPIEN ({reason}); see scripts/install_vulkan_cpu.sh")


def test_maniskill_training(tmp_path, maniskill_ready):
    """pick-cube: 200 agent steps (400 frames, action repeat 2) on the CPU render backend."""
    trainer, result, evals, train_rows = train_smoke(tmp_path, "pick-cube", 200, 100, 200)
    assert (trainer.spec.domain, trainer.spec.action_repeat, trainer.spec.has_success) == ("maniskill", 2, True)
    check_fixed_length_run(trainer, result, evals, 200, 100)
    assert [int(r["step"]) for r in evals] == [0, 400]
    check_success_rates(evals, train_rows)


def test_gym_pendulum_training(tmp_path):
    """gym/Pendulum-v1 only ever truncates (200 steps): episodic defaults to on (Gymnasium envs can terminate),
    yet the stored episode has terminated == 0 throughout."""
    trainer, result, evals, _ = train_smoke(tmp_path, "gym/Pendulum-v1", 200, 100, 200)
    assert (trainer.spec.domain, trainer.spec.action_repeat, trainer.spec.episode_length) == ("gym", 1, 200)
    assert [int(r["agent_step"]) for r in evals] == [0, 200] and [int(r["step"]) for r in evals] == [0, 200]
    # The first episode is stored at step 200; the seed_steps updates run then, at the last loop step.
    assert result.episodes == 1 and result.num_updates == 100
    assert trainer.agent.episodic and trainer.agent.model.termination is not None
    buf = trainer.buffer
    assert buf.num_stored_episodes == 1 and len(buf) == 201
    assert torch.count_nonzero(buf._data["terminated"][:201]) == 0  # truncation is not termination


def test_gym_episodic_training(tmp_path):
    """gym/InvertedPendulum-v5 terminates within a few steps under random actions: many short episodes, a
    termination head and a non-zero termination loss."""
    pytest.importorskip("mujoco")
    trainer, result, evals, train_rows = train_smoke(tmp_path, "gym/InvertedPendulum-v5", 200, 100, 100)
    assert trainer.spec.can_terminate and trainer.agent.episodic and trainer.agent.model.termination is not None
    assert len(evals) >= 2 and all(float(r["episode_length"]) < 1000 for r in evals)
    assert result.episodes > 5
    assert all(float(r["episode_terminated"]) == 1.0 for r in train_rows)
    losses = [float(r["termination_loss"]) for r in train_rows if r.get("termination_loss")]
    assert losses and all(x > 0 for x in losses)
    # Every stored episode ends with terminated == 1 in its last row and 0 before it.
    term = trainer.buffer._data["terminated"]
    for start, n in zip(trainer.buffer._starts, trainer.buffer._lens, strict=True):
        assert term[start + n - 1] == 1 and torch.count_nonzero(term[start:start + n - 1]) == 0


class PointMass(gym.Env):
    """A user environment: 1-D point mass with force actions in [-2, 2]; reward -|x - goal|; success when
    within 0.1 of the goal."""

    def __init__(self, seed: int | None = None) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
        self.x = self.v = self.goal = 0.0

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.v, self.goal])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v = float(self.np_random.uniform(-1, 1)), 0.0
        self.goal = float(self.np_random.uniform(-1, 1))
        return self._obs(), {}

    def step(self, action):
        self.v = 0.9 * self.v + 0.05 * float(np.clip(action[0], -2, 2))
        self.x = float(np.clip(self.x + self.v, -2, 2))
        dist = abs(self.x - self.goal)
        return self._obs(), -dist, False, False, {"success": float(dist < 0.1)}


def test_registered_user_env_training(tmp_path, monkeypatch):
    """A user env registered with register(name, factory, max_episode_steps=50) trains like any task."""
    monkeypatch.setattr(envs_registry, "CUSTOM", dict(envs_registry.CUSTOM))
    register("point-mass-test", PointMass, max_episode_steps=50)
    trainer, result, evals, train_rows = train_smoke(tmp_path, "point-mass-test", 150, 50, 50)
    assert (trainer.spec.domain, trainer.spec.episode_length, trainer.spec.obs_shape) == ("custom", 50, (3,))
    assert [int(r["agent_step"]) for r in evals] == [0, 50, 100, 150]
    assert [int(r["step"]) for r in evals] == [0, 50, 100, 150]
    assert result.episodes == 3 and result.num_updates == 50 + 100
    assert [int(float(r["episode_length"])) for r in train_rows] == [50, 50, 50]
    check_success_rates(evals, train_rows)
