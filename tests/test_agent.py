"""Agent update: worked initial losses, gradients change weights, target EMA, policy prior acting."""

import math

import torch

from tdmpc2.agent import TDMPC2, Batch
from tdmpc2.config import parse_overrides
from tdmpc2.envs import EnvSpec

from .conftest import tiny_overrides


def spec(obs=5, act=1, can_terminate=False):
    return EnvSpec(task="cartpole-balance", domain="dmcontrol", obs_shape=(obs,), action_dim=act, episode_length=500,
                   action_repeat=2, can_terminate=can_terminate)


def batch(B=16, H=3, obs=5, act=1, terminated=None):
    return Batch(obs=torch.randn(H + 1, B, obs), action=torch.rand(H, B, act) * 2 - 1, reward=torch.rand(H, B, 1),
                 terminated=torch.zeros(H, B, 1) if terminated is None else terminated)


def test_initial_reward_and_value_losses_equal_worked_value():
    agent = TDMPC2(parse_overrides(tiny_overrides()), spec())
    m = agent.update(batch())
    expected = math.log(101) * (1 + 0.5 + 0.25) / 3  # 2.692 (spec §2.2)
    assert abs(m["reward_loss"].item() - expected) < 1e-4
    assert abs(m["value_loss"].item() - expected) < 1e-4
    assert abs(expected - 2.692) < 1e-3


def test_update_changes_weights_and_lowers_loss_on_fixed_batch():
    torch.manual_seed(0)
    agent = TDMPC2(parse_overrides(tiny_overrides()), spec())
    b = batch()
    before = {k: v.clone() for k, v in agent.model.state_dict().items()}
    first = agent.update(b)["total_loss"].item()
    for _ in range(30):
        last = agent.update(b)["total_loss"].item()
    after = agent.model.state_dict()
    for name in ("encoder.0.weight", "dynamics.0.weight", "reward.2.weight", "Qs.layers.0.weight",
                 "pi_net.0.weight", "target_Qs.layers.0.weight"):
        assert not torch.equal(before[name], after[name]), name
    assert last < first
    # EMA target trails the online Q
    assert not torch.equal(after["target_Qs.layers.0.weight"], after["Qs.layers.0.weight"])
    assert agent.scale.value.item() >= 1.0


def test_metrics_are_detached_tensors():
    agent = TDMPC2(parse_overrides(tiny_overrides()), spec())
    m = agent.update(batch())
    assert {"consistency_loss", "reward_loss", "value_loss", "total_loss", "grad_norm", "pi_loss",
            "pi_scale"} <= set(m)
    assert all(isinstance(v, torch.Tensor) and not v.requires_grad for v in m.values())


def test_episodic_termination_head_and_loss():
    agent = TDMPC2(parse_overrides(tiny_overrides()), spec(can_terminate=True))
    assert agent.episodic and agent.model.termination is not None
    term = torch.zeros(3, 16, 1)
    term[2, :4] = 1
    m = agent.update(batch(terminated=term))
    assert m["termination_loss"].item() > 0 and "termination_f1" in m


def test_td_target_masks_termination_at_every_step(monkeypatch):
    """(1 - terminated) applies per horizon step (upstream issue #62), not only at the last."""
    agent = TDMPC2(parse_overrides(tiny_overrides(episodic="true")), spec())
    captured = {}
    real_soft_ce = __import__("tdmpc2.math", fromlist=["soft_ce"]).soft_ce

    def spy(logits, target, *a):
        if logits.dim() == 4:
            captured["td"] = target[0].clone()
        return real_soft_ce(logits, target, *a)

    monkeypatch.setattr("tdmpc2.agent.tmath.soft_ce", spy)
    monkeypatch.setattr(agent.model, "q_value", lambda z, *a, **k: torch.full((*z.shape[:-1], 1), 100.0))
    term = torch.zeros(3, 16, 1)
    term[0] = 1
    b = batch(terminated=term)
    agent.update(b)
    td = captured["td"]
    assert torch.allclose(td[0], b.reward[0])  # terminated at step 0: no bootstrap there
    assert torch.allclose(td[1], b.reward[1] + agent.discount * 100.0)


def test_act_shapes_and_policy_prior_mode():
    agent = TDMPC2(parse_overrides(tiny_overrides()), spec(act=2))
    a = agent.act(torch.randn(3, 5), t0=True)
    assert a.shape == (3, 2) and a.abs().max() <= 1
    prior = TDMPC2(parse_overrides(tiny_overrides(mpc="false")), spec(act=2))
    a1 = prior.act(torch.randn(1, 5), t0=True, eval_mode=True)
    assert a1.shape == (1, 2)
