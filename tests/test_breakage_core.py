"""Tests of the losses, targets and model parts that fail when the part breaks.

Expected values come from hand computation or an independent formula (numpy's percentile, Python's math), never
from the code path under test. Tolerances: float32 arithmetic, about 1e-6 relative per operation; sums of a few
dozen terms are compared at 1e-5.
"""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tdmpc2 import math as tm
from tdmpc2.agent import TDMPC2, Batch
from tdmpc2.config import parse_overrides
from tdmpc2.envs import EnvSpec
from tdmpc2.scale import RunningScale
from tdmpc2.world_model import WorldModel

from .conftest import tiny_overrides

K, VMIN, VMAX = 101, -10.0, 10.0
SPEC = EnvSpec(task="cartpole-balance", domain="dmcontrol", obs_shape=(5,), action_dim=1, episode_length=500,
               action_repeat=2)
# Two tasks of a set: one action dim of three in use with 100-step episodes, three dims with 1000-step episodes.
MT_SPEC = EnvSpec(task="mt30", domain="multitask", obs_shape=(5,), action_dim=3, episode_length=1000,
                  tasks=("short", "long"), action_dims=(1, 3), episode_lengths=(100, 1000))


def batch(B=16, H=3, obs=5, act=1, seed=1):
    g = torch.Generator().manual_seed(seed)
    return Batch(obs=torch.randn(H + 1, B, obs, generator=g), action=torch.rand(H, B, act, generator=g) * 2 - 1,
                 reward=torch.rand(H, B, 1, generator=g), terminated=torch.zeros(H, B, 1))


# -- soft_ce ----------------------------------------------------------------------------------------------------
def test_soft_ce_with_non_uniform_logits_matches_hand_computation():
    """target 1.0: symlog 1 = ln 2 lies between bins 53 and 54 (bin (s + 10) / 0.2 = 53.4657), weights 0.5343 and
    0.4657; the loss is -(w53 log p53 + w54 log p54) with p the softmax of the logits (computed in float64)."""
    logits = torch.linspace(-3.0, 4.0, K).sin() * 3  # far from uniform
    logits64 = logits.double().tolist()
    lse = math.log(sum(math.exp(v) for v in logits64))
    pos = (math.log(2.0) + 10.0) / 0.2
    off = pos - 53
    for target, (lo, w_lo, w_hi) in ((1.0, (53, 1 - off, off)), (0.0, (50, 1.0, 0.0))):
        expected = -(w_lo * (logits64[lo] - lse) + w_hi * (logits64[lo + 1] - lse))
        got = tm.soft_ce(logits.view(1, K), torch.tensor([[target]]), K, VMIN, VMAX).item()
        assert math.isclose(got, expected, rel_tol=1e-5), target  # float32 log_softmax: ~1e-6 relative
    # two different targets give different losses on these logits (a constant target would not)
    a = tm.soft_ce(logits.view(1, K), torch.tensor([[1.0]]), K, VMIN, VMAX)
    b = tm.soft_ce(logits.view(1, K), torch.tensor([[-5.0]]), K, VMIN, VMAX)
    assert (a - b).abs().item() > 0.1


# -- RunningScale -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 7, 16, 101])
def test_running_scale_percentiles_match_numpy(n):
    """5th and 95th percentiles with linear interpolation (spec §2.7) are numpy's default ('linear') method."""
    x = torch.randn(n, 1, generator=torch.Generator().manual_seed(n)) * 7
    p = RunningScale(0.01)._percentile(x)
    expected = np.percentile(x.double().numpy()[:, 0], [5, 95])
    np.testing.assert_allclose(p.flatten().double().numpy(), expected, rtol=1e-6, atol=1e-6)


def test_running_scale_next_value_is_an_ema_of_the_clamped_range():
    s = RunningScale(0.1)
    x = torch.arange(21, dtype=torch.float32).view(21, 1)  # P5 = 1, P95 = 19: range 18
    assert s.next_value(x, torch.tensor([2.0])).item() == pytest.approx(0.9 * 2 + 0.1 * 18, rel=1e-6)
    tight = torch.full((21, 1), 3.0)  # range 0, clamped to 1
    assert s.next_value(tight, torch.tensor([2.0])).item() == pytest.approx(0.9 * 2 + 0.1 * 1, rel=1e-6)


def test_update_moves_the_running_scale_by_the_percentile_formula(monkeypatch):
    """After each update the agent's scale equals lerp(previous, max(P95 - P5, 1), tau) of the Q values the policy
    loss saw at t=0 (recorded on the way in; the expected value is computed with numpy)."""
    agent = TDMPC2(parse_overrides(tiny_overrides(num_q=2)), SPEC)
    torch.nn.init.normal_(agent.model.Qs.layers[-1].weight, std=2.0)  # Q values spread over far more than 1
    seen = []
    real = RunningScale.next_value

    def recording(self, x, value):
        seen.append((x.detach().double().numpy()[:, 0].copy(), value.item()))
        return real(self, x, value)

    monkeypatch.setattr(RunningScale, "next_value", recording)
    b = batch()
    for _ in range(3):
        seen.clear()
        before = agent.scale.value.item()
        agent.update(b)
        (q0, value_in), = seen
        assert value_in == before
        p5, p95 = np.percentile(q0, [5, 95])
        expected = before + agent.cfg.tau * (max(p95 - p5, 1.0) - before)
        assert agent.scale.value.item() == pytest.approx(expected, rel=1e-6)
    assert agent.scale.value.item() > 1.0 + 1e-3  # the test is not vacuous: the scale moved


# -- task embedding ---------------------------------------------------------------------------------------------
def test_task_embedding_lookups_are_renormalised_to_norm_one():
    cfg = parse_overrides(tiny_overrides(task="mt30"))
    model = WorldModel(cfg, (5,), 3, action_dims=[1, 3])
    with torch.no_grad():
        model.task_emb.weight.copy_(torch.randn(model.task_emb.weight.shape) * 10)  # norms ~ 10 * sqrt(dim)
    emb = model._with_task(torch.zeros(2, 4), torch.tensor([0, 1]))[:, 4:]
    # max_norm=1 rescales by 1 / (norm + 1e-7): float32 norms of 1 within 1e-5
    torch.testing.assert_close(emb.norm(dim=-1), torch.ones(2), atol=1e-5, rtol=0)


# -- Q ensemble dropout -----------------------------------------------------------------------------------------
def test_q_dropout_reference_is_active_in_training_only():
    """q_dropout=reference: the online Qs in train mode give different logits on two calls with the same input
    (dropout masks); in eval mode, and for the target Qs in either mode, identical ones. 2 members x 64 rows x 32
    units with p = 0.01: the chance that no unit is dropped is 0.99^4096 < 1e-17."""
    cfg = parse_overrides(tiny_overrides(num_q=2, q_dropout="reference"))
    assert cfg.dropout == 0.01
    model = WorldModel(cfg, (5,), 1)
    for layer in model.Qs.layers:
        torch.nn.init.normal_(layer.weight, std=0.5)
    model.target_Qs.load_state_dict(model.Qs.state_dict())
    z, a = torch.randn(64, cfg.latent_dim), torch.rand(64, 1)
    with torch.no_grad():
        model.train()
        q1, q2 = model.q_logits(z, a), model.q_logits(z, a)
        t1, t2 = model.q_logits(z, a, target=True), model.q_logits(z, a, target=True)
        model.eval()
        e1, e2 = model.q_logits(z, a), model.q_logits(z, a)
    assert not torch.equal(q1, q2)
    assert torch.equal(e1, e2) and torch.equal(t1, t2) and torch.equal(t1, e1)
    # rows hit by a dropped unit differ; most rows do not (each of 32 units dropped with p = 0.01)
    changed = (q1 != q2).any(-1).float().mean().item()
    assert 0.05 < changed < 0.6


def test_q_dropout_paper_is_active_in_every_q_evaluation():
    """The default q_dropout=paper (the paper-era code): the online and the target Qs draw dropout masks in train
    and in eval mode (TD targets and planning), with the same rate as in the losses; the rest of the model still
    follows train()/eval(). Same odds as above."""
    cfg = parse_overrides(tiny_overrides(num_q=2))
    assert cfg.q_dropout == "paper"
    model = WorldModel(cfg, (5,), 1)
    for layer in model.Qs.layers:
        torch.nn.init.normal_(layer.weight, std=0.5)
    model.target_Qs.load_state_dict(model.Qs.state_dict())
    z, a = torch.randn(64, cfg.latent_dim), torch.rand(64, 1)
    rates = []
    with torch.no_grad():
        for mode in (True, False):
            model.train(mode)
            assert model.training is mode and model.dynamics.training is mode
            for target in (False, True):
                q1, q2 = model.q_logits(z, a, target=target), model.q_logits(z, a, target=target)
                assert not torch.equal(q1, q2), (mode, target)
                rates.append((q1 != q2).any(-1).float().mean().item())
        # the same function as with dropout switched off, up to the masks: the mean over many draws converges to it
        model.Qs.train(False)
        off = model.q_logits(z, a)
        model.eval()
        mean = torch.stack([model.q_logits(z, a) for _ in range(400)]).mean(0)
    assert all(0.05 < r < 0.6 for r in rates), rates
    assert (mean - off).abs().mean() < 0.1 * (off - off.mean(-1, keepdim=True)).abs().mean()


# -- TD target --------------------------------------------------------------------------------------------------
def _constant_head(layer, values: list[float]) -> None:
    """Make ensemble member i output logits peaked (+60) at the bin of ``values[i]`` whatever the input: decoded Q
    = symexp(bin) up to 1e-20 of softmax mass elsewhere."""
    bins = torch.linspace(VMIN, VMAX, K)
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.zero_()
        for i, v in enumerate(values):
            k = int(torch.argmin((bins - tm.symlog(torch.tensor(v))).abs()))
            layer.bias[i, k] = 60.0


def test_td_target_is_reward_plus_discounted_min_of_the_two_target_qs(monkeypatch):
    """num_q=2: the target Qs output 6.389 (member 0) and 1.718 (member 1), symexp(2) and symexp(1); the TD target
    is r + 0.99 * 1.718 (the min), not the max, the mean or member 0's value."""
    agent = TDMPC2(parse_overrides(tiny_overrides(num_q=2)), SPEC)
    _constant_head(agent.model.target_Qs.layers[-1], [math.e**2 - 1, math.e - 1])
    captured = {}
    real_soft_ce = tm.soft_ce

    def spy(logits, target, *a):
        if logits.dim() == 4:
            captured["td"] = target[0].clone()
        return real_soft_ce(logits, target, *a)

    monkeypatch.setattr("tdmpc2.agent.tmath.soft_ce", spy)
    b = batch()
    agent.update(b)
    gamma = (500 / 5 - 1) / (500 / 5)  # 0.99 (discount heuristic, episode length 500)
    # float32: symexp(1) decoded through softmax and exp, then one multiply-add: 1e-5 absolute
    torch.testing.assert_close(captured["td"], b.reward + gamma * (math.e - 1), atol=1e-5, rtol=1e-6)


# -- discounts per task -----------------------------------------------------------------------------------------
def test_per_task_discounts_follow_each_tasks_episode_length(monkeypatch):
    """Episode lengths 100 and 1000: gamma = (L/5 - 1) / (L/5) clipped to [0.95, 0.995], i.e. 0.95 and 0.995; the
    TD target of each row uses its own task's discount."""
    agent = TDMPC2(parse_overrides(tiny_overrides(task="mt30", num_q=2)), MT_SPEC)
    torch.testing.assert_close(agent.discount, torch.tensor([0.95, 0.995]), atol=1e-7, rtol=0)
    _constant_head(agent.model.target_Qs.layers[-1], [math.e - 1, math.e - 1])
    captured = {}
    real_soft_ce = tm.soft_ce

    def spy(logits, target, *a):
        if logits.dim() == 4:
            captured["td"] = target[0].clone()
        return real_soft_ce(logits, target, *a)

    monkeypatch.setattr("tdmpc2.agent.tmath.soft_ce", spy)
    b = batch(B=4, act=3)
    b.task = torch.tensor([0, 1, 1, 0])
    agent.update(b)
    gammas = torch.tensor([0.95, 0.995, 0.995, 0.95]).view(1, 4, 1)
    torch.testing.assert_close(captured["td"], b.reward + gammas * (math.e - 1), atol=1e-5, rtol=1e-6)


# -- policy prior -----------------------------------------------------------------------------------------------
def test_reference_entropy_scales_by_the_tasks_active_action_dims():
    """entropy=reference: scaled_entropy = -A_task * (pre-squash Gaussian log-prob), where the log-prob is summed
    over all 3 (padded) dims, masked ones contributing -0.5 ln(2 pi) each; A_task = 1 and 3 here. The noise eps is
    redrawn from the same seed; mean and log_std come from the network output, masked by hand."""
    cfg = parse_overrides(tiny_overrides(task="mt30", entropy="reference"))
    model = WorldModel(cfg, (5,), 3, action_dims=[1, 3])
    torch.nn.init.normal_(model.pi_net[-1].weight, std=0.5)
    z, task = torch.randn(2, cfg.latent_dim), torch.tensor([0, 1])
    with torch.no_grad():
        torch.manual_seed(5)
        _, info = model.pi(z, task)
        torch.manual_seed(5)
        eps = torch.randn(2, 3)
        raw = model.pi_net(model._with_task(z, task))[:, 3:]
    masks = torch.tensor([[1.0, 0, 0], [1, 1, 1]])
    log_std = (cfg.log_std_min + 0.5 * (cfg.log_std_max - cfg.log_std_min) * (torch.tanh(raw) + 1)) * masks
    eps = eps * masks
    for i, dims in enumerate((1, 3)):
        gauss = sum(-0.5 * eps[i, j].item() ** 2 - log_std[i, j].item() - 0.5 * math.log(2 * math.pi)
                    for j in range(3))
        # the reference's ratio L / (L + 1e-8) differs from 1 by < 1e-6 relative here (|L| > 1)
        assert info["scaled_entropy"][i].item() == pytest.approx(-dims * gauss, rel=1e-5), i


def test_policy_loss_reaches_the_policy_only():
    """The policy loss's Q is evaluated with detached weights and on detached latents: after an update no world-model
    parameter holds a gradient, and the policy loss on its own gives gradients to pi_net and none to the Qs."""
    agent = TDMPC2(parse_overrides(tiny_overrides(num_q=2)), SPEC)
    for layer in agent.model.Qs.layers:
        torch.nn.init.normal_(layer.weight, std=0.5)
    agent.update(batch())
    for name, p in agent.model.named_parameters():
        assert p.grad is None, name
    zs = torch.randn(4, 8, agent.cfg.latent_dim)
    agent.model.train()
    loss, _, _ = agent._pi_loss(zs, None, agent.scale.value)
    loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in agent.model.Qs.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.model.pi_net.parameters())


# -- consistency loss -------------------------------------------------------------------------------------------
def test_consistency_loss_is_rho_weighted_over_the_horizon():
    """consistency = sum_t rho^t mse(d(z_t, a_t), h(s_{t+1})) / H, from the model's encoder and dynamics rolled
    out by hand (rho = 0.5, H = 3)."""
    agent = TDMPC2(parse_overrides(tiny_overrides()), SPEC)
    b = batch()
    model = agent.model
    with torch.no_grad():
        target = model.encode(b.obs[1:])
        z = model.encode(b.obs[0])
        terms = []
        for t in range(3):
            z = model.next(z, b.action[t])
            terms.append(F.mse_loss(z, target[t]).item())
    expected = sum(0.5**t * terms[t] for t in range(3)) / 3
    assert len({round(x, 12) for x in terms}) == 3  # distinct per-step errors: the weights matter
    m = agent.update(b)
    assert m["consistency_loss"].item() == pytest.approx(expected, rel=1e-5)
