"""`tdmpc2 evaluate` acts with the checkpoint's weights and running scale, not a freshly initialised agent's."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import tdmpc2.agent
from tdmpc2 import checkpoint as ckpt_io
from tdmpc2.agent import TDMPC2
from tdmpc2.cli import main
from tdmpc2.config import parse_overrides
from tdmpc2.envs import make_env, register
from tdmpc2.envs import registry as envs_registry

from .conftest import tiny_overrides

SHORT = "cartpole-evalshort"


class _Toy(gym.Env):
    """5-d observations, one action, reward -(a - 0.5)^2: a cheap environment (no simulator to load)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.standard_normal(5).astype(np.float32), {}

    def step(self, action):
        obs = self.np_random.standard_normal(5).astype(np.float32)
        return obs, -float((action[0] - 0.5) ** 2), False, False, {}


def _short(seed: int = 0):
    return _Toy()


@pytest.fixture
def short_task(monkeypatch):
    monkeypatch.setattr(envs_registry, "CUSTOM", dict(envs_registry.CUSTOM))
    register(SHORT, _short, max_episode_steps=10)
    return SHORT


def test_evaluate_loads_the_checkpoints_weights(short_task, tmp_path, monkeypatch, capsys):
    cfg = parse_overrides(tiny_overrides(task=short_task, eval_episodes=1, seed=3))
    _, spec = make_env(cfg)
    torch.manual_seed(3)
    saved = TDMPC2(cfg, spec)
    with torch.no_grad():  # a "trained" agent: every weight moved away from its initialisation
        for p in saved.model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
        saved.scale.value.fill_(3.5)
    path = tmp_path / "trained.pt"
    ckpt_io.atomic_save(ckpt_io.make_checkpoint(saved, {}), path)

    built = []

    class Recording(TDMPC2):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            built.append(self)

    monkeypatch.setattr(tdmpc2.agent, "TDMPC2", Recording)
    assert main(["evaluate", f"checkpoint={path}", "eval_episodes=1", "progress=false"]) == 0
    assert f"{short_task}: reward" in capsys.readouterr().out
    (agent,) = built
    fresh = TDMPC2(cfg, spec).model.state_dict()
    for k, v in saved.model.state_dict().items():
        assert torch.equal(agent.model.state_dict()[k], v), k
    assert not torch.equal(fresh["encoder.0.weight"], saved.model.state_dict()["encoder.0.weight"])
    assert agent.scale.value.item() == 3.5
    # the evaluated agent plans like the saved one (same seed, same weights)
    obs = torch.randn(1, *spec.obs_shape)
    torch.manual_seed(7)
    a_saved = saved.act(obs, t0=True, eval_mode=True)
    torch.manual_seed(7)
    a_eval = agent.act(obs, t0=True, eval_mode=True)
    assert torch.equal(a_saved, a_eval)
