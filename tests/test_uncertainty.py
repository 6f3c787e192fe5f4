"""Test-time regularization (paper appendix "Test-Time Regularization for Offline RL"): the uncertainty penalty
u = c * |avg q| * std q of the Q-ensemble, subtracted from MPPI's objective at every planning step."""

import dataclasses
import itertools
import math

import pytest
import torch

from tdmpc2 import math as tmath
from tdmpc2.agent import TDMPC2
from tdmpc2.config import ConfigError, parse_overrides
from tdmpc2.envs import EnvSpec
from tdmpc2.planner import MPPI
from tdmpc2.world_model import WorldModel

from .conftest import tiny_overrides

SPEC = EnvSpec(task="cartpole-balance", domain="dmcontrol", obs_shape=(5,), action_dim=2, episode_length=500,
               action_repeat=2, can_terminate=False)
B = 20.0  # symlog range of the stubs' two bins


def encode(v: torch.Tensor) -> torch.Tensor:
    """Logits over bins [-B, B] that two_hot_inv decodes to v (..., 1) -> (..., 2)."""
    p = ((tmath.symlog(v) / B + 1) / 2).clamp(1e-6, 1 - 1e-6)
    return torch.cat([torch.log1p(-p), torch.log(p)], dim=-1)


class EnsembleStub:
    """Latents unchanged, a zero policy prior; Q member n at action a is ``members(a)[n]`` (a summed over action
    dims), decoded through the real two_hot_inv, and Q(z, a) their mean; the reward is ``reward_scale * a``."""

    episodic = False

    def __init__(self, members, A=1, reward_scale=0.0):
        self.members, self.A, self.reward_scale = members, A, reward_scale
        self.bins = torch.tensor([-B, B])
        self.action_masks = torch.ones(1, A)

    def paired_weights(self):
        return None

    def next_and_reward(self, z, a, task=None, paired=None):
        return z, self.reward_scale * a.sum(-1, keepdim=True)

    def next(self, z, a, task=None):
        return z

    def pi(self, z, task=None):
        a = torch.zeros(*z.shape[:-1], self.A)
        return a, {"mean": a}

    def q_logits(self, z, a, task=None, target=False, detach=False, members=None):
        return encode(torch.stack(self.members(a.sum(-1, keepdim=True))))

    def q_value(self, z, a, task=None, reduce="avg", target=False, detach=False):
        return tmath.two_hot_inv(self.q_logits(z, a), self.bins).mean(0)


def randomize_qs(model: WorldModel) -> WorldModel:
    """The Q-functions' output layers start at zero (all members agree): give them distinct random weights."""
    with torch.no_grad():
        for p in model.Qs.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return model


def planner(A=1, **kw):
    return MPPI(parse_overrides(tiny_overrides(**kw)), A)


def test_penalty_matches_hand_computation():
    q = [1.0, 2.0, 3.0, 6.0]
    stub = EnsembleStub(lambda a: [torch.full_like(a, v) for v in q])
    u = MPPI.uncertainty(stub, torch.zeros(1, 4), torch.zeros(1, 1), None, 0.01)
    mean = sum(q) / 4
    std = math.sqrt(sum((v - mean) ** 2 for v in q) / 3)  # unbiased, N - 1
    assert torch.allclose(u, torch.tensor([[0.01 * mean * std]]), rtol=1e-4)
    # a negative mean value scales by its magnitude: still a penalty
    stub = EnsembleStub(lambda a: [torch.full_like(a, -1.0), torch.full_like(a, -3.0)])
    u = MPPI.uncertainty(stub, torch.zeros(1, 4), torch.zeros(1, 1), None, 0.1)
    assert torch.allclose(u, torch.tensor([[0.1 * 2.0 * math.sqrt(2.0)]]), rtol=1e-4)


def test_estimate_value_subtracts_undiscounted_penalty_at_every_step():
    """On a real (random) world model: V_c = V_0 - sum_{h<H} u(z_h, a_h) - u(z_H, pi(z_H)) (the appendix's
    Eq. appendix-mppi-uncertainty), with the members' Qs evaluated one by one here."""
    torch.manual_seed(0)
    # q_dropout=reference: deterministic Q evaluations in eval mode, so the members can be evaluated again here
    cfg = parse_overrides(tiny_overrides(num_q=5, horizon=3, q_dropout="reference"))
    model = randomize_qs(WorldModel(cfg, (5,), 2).eval())
    mppi, c, H, N, S = MPPI(cfg, 2), 0.05, 3, 2, 6
    z = model.encode(torch.randn(N, 5)).unsqueeze(1).expand(N, S, -1)
    actions = torch.rand(H, N, S, 2) * 2 - 1
    with torch.no_grad():
        torch.manual_seed(1)
        v0 = mppi.estimate_value(model, z, actions, None, 0.9)
        torch.manual_seed(1)
        vc = mppi.estimate_value(model, z, actions, None, 0.9, None, c)
        torch.manual_seed(1)  # the same policy-prior draw at z_H as inside estimate_value

        def u(z, a):
            qs = torch.stack([tmath.two_hot_inv(model.q_logits(z, a, members=torch.tensor([i])), model.bins)[0]
                              for i in range(5)])
            mean = qs.sum(0) / 5
            std = ((qs - mean).pow(2).sum(0) / 4).sqrt()
            return c * mean.abs() * std

        total, zh = torch.zeros(N, S, 1), z
        for h in range(H):
            total = total + u(zh, actions[h])
            zh = model.next(zh, actions[h])
        a_H, _ = model.pi(zh)
        total = total + u(zh, a_H)
    assert (total > 0).all()
    assert torch.allclose(vc, v0 - total, atol=1e-5, rtol=1e-5)


def _reference_estimate_value(self, model, z, actions, task, discount, paired=None, uncertainty_coef=0.0):
    """estimate_value as it was before the uncertainty penalty (a verbatim copy)."""
    assert uncertainty_coef == 0.0
    G = torch.zeros(*z.shape[:-1], 1, device=z.device)
    disc = 1.0
    alive = torch.ones_like(G)
    for t in range(self.horizon):
        z, r = model.next_and_reward(z, actions[t], task, paired)
        G = G + disc * alive * r
        disc = disc * discount
        if model.episodic:
            done = (torch.sigmoid(model.termination_logits(z, task).float()) > 0.5).float()
            alive = alive * (1 - done)
    a, _ = model.pi(z, task)
    return G + disc * alive * model.q_value(z, a, task, reduce="avg")


@pytest.mark.parametrize("episodic", [False, True])
def test_zero_coef_plans_exactly_as_before(monkeypatch, episodic):
    torch.manual_seed(0)
    cfg = parse_overrides(tiny_overrides(num_q=5, iterations=2, uncertainty_coef=0.0, uncertainty_train="true"))
    model = randomize_qs(WorldModel(cfg, (5,), 2, episodic=episodic).eval())
    z = model.encode(torch.randn(3, 5))
    args = (model, z, torch.zeros(3, 3, 2), torch.tensor([True, False, True]), 0.99)
    results = {}
    for name in ("new", "old"):
        mppi = MPPI(cfg, 2)
        if name == "old":
            monkeypatch.setattr(MPPI, "estimate_value", _reference_estimate_value)
        for eval_mode in (True, False):
            torch.manual_seed(7)
            results[name, eval_mode] = mppi.plan(*args, eval_mode=eval_mode)
    for eval_mode in (True, False):
        new, old = results["new", eval_mode], results["old", eval_mode]
        assert all(torch.equal(x, y) for x, y in zip(new, old, strict=True))


def _disagreeing_high_region(a):
    """Mean Q 10 + a (best at a = +1; the stubs' rewards, a, agree); the two members disagree by +-3(a + 1)
    (agree at a = -1)."""
    return [10 + a + 3 * (a + 1), 10 + a - 3 * (a + 1)]


def test_larger_coef_prefers_agreeing_members():
    stub = EnsembleStub(_disagreeing_high_region, reward_scale=1.0)
    z, prev, t0 = torch.zeros(4, 3), torch.zeros(3, 4, 1), torch.ones(4, dtype=torch.bool)
    first, means = [], []
    for c in (0.0, 0.01, 0.02, 0.025, 0.3):
        torch.manual_seed(0)
        action, mean, _ = planner(num_samples=256, num_elites=32, iterations=6, num_pi_trajs=0,
                               uncertainty_coef=c).plan(stub, z, prev, t0, 0.99, eval_mode=True)
        first.append(action.mean().item())
        means.append(mean[0].mean().item())
    assert first[0] > 0.8 and means[0] > 0.8  # no penalty: the higher mean Q
    assert first[-1] < -0.8 and means[-1] < -0.8  # strong penalty: where the members agree
    # per step a - c (10 + a) 3 sqrt(2) (a + 1): at c = 0.02 the optimum is inside, a = (1 / (0.06 sqrt 2) - 11) / 2
    assert abs(means[2] - 0.39) < 0.2, means
    assert all(b < a + 1e-3 for a, b in itertools.pairwise(means)), means  # moves monotonically with c


def test_penalty_only_in_evaluation_by_default():
    stub = EnsembleStub(_disagreeing_high_region, reward_scale=1.0)
    z, prev, t0 = torch.zeros(4, 3), torch.zeros(3, 4, 1), torch.ones(4, dtype=torch.bool)

    def run(eval_mode, evaluating=None, **kw):
        torch.manual_seed(0)
        return planner(num_pi_trajs=0, num_samples=64, num_elites=8, iterations=3, **kw).plan(
            stub, z, prev, t0, 0.99, eval_mode=eval_mode, evaluating=evaluating)

    off_train, on_train = run(False), run(False, uncertainty_coef=0.3)
    assert all(torch.equal(x, y) for x, y in zip(off_train, on_train, strict=True))  # training planning unchanged
    off_eval, on_eval = run(True), run(True, uncertainty_coef=0.3)
    assert not torch.equal(off_eval[1], on_eval[1])
    assert on_eval[1][0].mean() < off_eval[1][0].mean()
    # uncertainty_train=true: the penalty also while collecting data
    both = run(False, uncertainty_coef=0.3, uncertainty_train="true")
    assert not torch.equal(off_train[1], both[1])
    # evaluation with exploration noise (eval_noise=true: eval_mode false, evaluating true) is penalized
    noisy_eval = run(False, evaluating=True, uncertainty_coef=0.3)
    assert torch.equal(noisy_eval[1], both[1])


def test_agent_applies_penalty_in_evaluation_only():
    obs = torch.randn(2, 5)

    def act(eval_mode, **kw):
        torch.manual_seed(0)
        agent = TDMPC2(parse_overrides(tiny_overrides(num_q=5, **kw)), SPEC)
        randomize_qs(agent.model)
        a = agent.act(obs, t0=True, eval_mode=eval_mode)
        return a, agent.plan_mean

    for eval_mode in (False, True):
        a0, m0 = act(eval_mode)
        a1, m1 = act(eval_mode, uncertainty_coef=1.0)
        assert torch.equal(a0, a1) == (not eval_mode) and torch.equal(m0, m1) == (not eval_mode)
    _, m2 = act(False, uncertainty_coef=1.0, uncertainty_train="true")
    assert not torch.equal(m2, act(False)[1])


def test_config_keys():
    cfg = parse_overrides([])
    assert cfg.uncertainty_coef == 0.0 and cfg.uncertainty_train is False
    assert parse_overrides(["uncertainty_coef=0.01"]).uncertainty_coef == 0.01
    with pytest.raises(ConfigError):
        parse_overrides(["uncertainty_coef=-0.1"])
    with pytest.raises(ConfigError, match="num_q=1 must be >= 2"):  # the config refuses one Q-function
        parse_overrides(["uncertainty_coef=0.01", "num_q=1"])
    # The planner's own check, for a config built without validation (dataclasses.replace skips it).
    one_q = dataclasses.replace(parse_overrides(["uncertainty_coef=0.01"]), num_q=1)
    with pytest.raises(ValueError, match=r"spread of at least 2 Q-functions \(num_q >= 2\)"):
        MPPI(one_q, 1)
    MPPI(dataclasses.replace(one_q, uncertainty_coef=0.0), 1)  # without the penalty one Q-function is no error
