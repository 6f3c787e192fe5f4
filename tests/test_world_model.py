"""World model: parameter counts (paper table / spec §1.4), initialization, ensemble, shapes, masks."""

import pytest
import torch
from torch import nn

from tdmpc2 import tasks as T
from tdmpc2.config import parse_overrides
from tdmpc2.nn import Ensemble, mlp, select_members
from tdmpc2.world_model import WorldModel


def build(args, obs=39, act=6, action_dims=None, episodic=False, meta=True):
    cfg = parse_overrides(args)
    if meta:
        with torch.device("meta"):
            return WorldModel(cfg, (obs,), act, action_dims=action_dims, episodic=episodic)
    return WorldModel(cfg, (obs,), act, action_dims=action_dims, episodic=episodic)


def test_paper_5m_mt80_count_is_exact():
    m = build(["task=mt80", "model_size=5"], action_dims=T.task_set_facts("mt80")["action_dims"])
    assert m.component_sizes() == {
        "encoder": 167_936, "dynamics": 843_264, "reward": 631_397, "policy": 582_668, "Q": 3_156_985,
        "task": 7_680, "total": 5_389_930,
    }


def test_single_task_5m_walker_count():
    assert build(["model_size=5"], obs=24, act=6).component_sizes()["total"] == 4_960_618


@pytest.mark.parametrize(
    ("size", "mt80", "mt30"),
    [(1, 1.44e6, 1.43e6), (5, 5.39e6, 5.24e6), (19, 18.97e6, 16.03e6), (48, 48.79e6, 48.24e6),
     (317, 317.38e6, 317.32e6)],
)
def test_all_sizes_match_spec_counts(size, mt80, mt30):
    for task, expected in (("mt80", mt80), ("mt30", mt30)):
        facts = T.task_set_facts(task)
        m = build([f"task={task}", f"model_size={size}"], obs=facts["obs_dim"], act=facts["action_dim"],
                  action_dims=facts["action_dims"])
        total = m.component_sizes()["total"]
        assert abs(total - expected) <= 0.005e6, (task, size, total)


def test_initialization():
    m = build(["model_size=5"], obs=24, act=6, meta=False)
    assert torch.all(m.reward[-1].weight == 0) and torch.all(m.Qs.layers[-1].weight == 0)
    w = m.Qs.layers[0].weight
    assert abs(w.std().item() - 0.02) < 1e-3 and torch.all(m.Qs.layers[0].bias == 0)
    assert abs(m.dynamics[0].weight.std().item() - 0.02) < 1e-3
    assert m.pi_net[-1].weight.abs().sum() > 0  # pi head is not zeroed
    z, a = torch.rand(4, 512), torch.rand(4, 6)
    # uniform softmax over symmetric bins decodes to 0 (up to float error of the bin sum)
    assert m.reward_value(z, a).abs().max() < 1e-6 and m.q_value(z, a).abs().max() < 1e-6
    _, info = m.pi(torch.rand(256, 512))
    assert abs(info["log_std"].mean().item() + 4.0) < 0.5  # initial std ~ e^-4 (spec §8.10)
    for p_t, p in zip(m.target_Qs.parameters(), m.Qs.parameters(), strict=True):
        assert torch.equal(p_t, p) and not p_t.requires_grad


def test_ensemble_equals_loop_over_members():
    torch.manual_seed(0)
    ens = Ensemble(3, 10, [16, 16], 7, dropout=0.0)
    for layer in ens.layers:
        nn.init.normal_(layer.weight, std=0.3)
        nn.init.normal_(layer.bias, std=0.1)
        if layer.ln is not None:
            nn.init.normal_(layer.ln.weight, mean=1.0, std=0.1)
            nn.init.normal_(layer.ln.bias, std=0.1)
    x = torch.randn(2, 5, 10)
    out = ens(x)
    assert out.shape == (3, 2, 5, 7)
    for q in range(3):
        net = mlp(10, [16, 16], 7)
        for i, layer in enumerate(ens.layers):
            net[i].weight.data.copy_(layer.weight[q])
            net[i].bias.data.copy_(layer.bias[q])
            if layer.ln is not None:
                net[i].ln.weight.data.copy_(layer.ln.weight[q])
                net[i].ln.bias.data.copy_(layer.ln.bias[q])
        assert torch.allclose(net(x), out[q], atol=1e-5)


def test_selected_members_equal_indexing_the_full_ensemble():
    torch.manual_seed(0)
    ens = Ensemble(5, 10, [16, 16], 7)
    for layer in ens.layers:
        nn.init.normal_(layer.weight, std=0.3)
    x = torch.randn(4, 10)
    members = torch.tensor([3, 1])
    assert torch.equal(select_members(ens.layers[0].weight, members), ens.layers[0].weight[members])
    assert torch.allclose(ens(x, members=members), ens(x)[members], atol=1e-6)


def test_ensemble_dropout_masks_differ_per_member():
    ens = Ensemble(4, 8, [64, 64], 3, dropout=0.5).train()
    for layer in ens.layers:
        nn.init.normal_(layer.weight)
    out = ens(torch.ones(1, 8))
    assert not torch.allclose(out[0], out[1])


def test_detached_q_passes_gradient_to_input_only():
    m = build(["model_size=1"], obs=5, act=1, meta=False)
    nn.init.normal_(m.Qs.layers[-1].weight)
    z = torch.rand(3, m.cfg.latent_dim, requires_grad=True)
    m.q_value(z, torch.zeros(3, 1), detach=True).sum().backward()
    assert z.grad is not None and z.grad.abs().sum() > 0
    assert all(p.grad is None for p in m.Qs.parameters())


def test_multitask_masks_and_embedding():
    facts = T.task_set_facts("mt30")
    m = build(["task=mt30", "model_size=1"], obs=facts["obs_dim"], act=facts["action_dim"],
              action_dims=facts["action_dims"], meta=False)
    task = torch.tensor([6, 0])  # acrobot (A=1), walker (A=6)
    z = m.encode(torch.rand(2, facts["obs_dim"]), task)
    a, _ = m.pi(z, task)
    assert torch.all(a[0, 1:] == 0) and torch.all(a[1] != 0)
    assert m.task_emb(task).norm(dim=-1).max() <= 1 + 1e-6
    # (T, B, D) inputs broadcast a (B,) task vector
    zs = torch.rand(4, 2, m.cfg.latent_dim)
    assert m.next(zs, torch.zeros(4, 2, 6), task).shape == (4, 2, m.cfg.latent_dim)


def test_pixel_encoder_shapes():
    cfg = parse_overrides(["obs=rgb", "model_size=5", "latent_dim=512"])
    m = WorldModel(cfg, (9, 64, 64), 2)
    z = m.encode(torch.randint(0, 255, (3, 9, 64, 64), dtype=torch.uint8))
    assert z.shape == (3, 512)
    assert torch.allclose(z.view(3, -1, 8).sum(-1), torch.ones(3, 64), atol=1e-5)


def test_simnorm_groups_sum_to_one():
    m = build(["model_size=1"], obs=5, act=1, meta=False)
    z = m.encode(torch.randn(4, 5))
    assert torch.allclose(z.view(4, -1, 8).sum(-1), torch.ones(4, z.shape[-1] // 8), atol=1e-5)


@pytest.mark.parametrize("mode", ["reference", "squashed", "paper"])
def test_entropy_terms_follow_their_formulas(mode):
    """The policy loss's entropy term under each entropy= choice, against the formula written out by hand (and, for
    the squashed policy, against torch.distributions' tanh-transformed Normal)."""
    from torch.distributions import Normal, TransformedDistribution
    from torch.distributions.transforms import TanhTransform

    m = build(["model_size=1", f"entropy={mode}"], obs=5, act=3, meta=False)
    nn.init.normal_(m.pi_net[-1].weight, std=0.5)
    z = torch.rand(64, m.cfg.latent_dim)
    torch.manual_seed(1)
    action, info = m.pi(z)
    torch.manual_seed(1)
    mean, raw = m.pi_net(z).chunk(2, dim=-1)
    log_std = m.cfg.log_std_min + 0.5 * (m.cfg.log_std_max - m.cfg.log_std_min) * (torch.tanh(raw) + 1)
    eps = torch.randn_like(mean)
    pre = mean + eps * log_std.exp()
    assert torch.allclose(action, torch.tanh(pre), atol=1e-6)
    gauss = (-0.5 * eps.pow(2) - log_std).sum(-1, keepdim=True)
    jac = torch.log(torch.relu(1 - torch.tanh(pre).pow(2)) + 1e-6).sum(-1, keepdim=True)
    c, A = 0.9189385175704956, 3
    expected = {
        "reference": -A * (gauss - A * c),
        "squashed": -(gauss - A * c - jac),
        "paper": -(A * (gauss - c) - jac),
    }[mode]
    assert torch.allclose(info["scaled_entropy"], expected, rtol=1e-4, atol=1e-3)
    if mode == "squashed":
        dist = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform()])
        ok = (torch.tanh(pre).abs() < 0.99).all(-1)  # away from the saturation clamp of the 1e-6 epsilon
        ref = -dist.log_prob(torch.tanh(pre).clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1, keepdim=True)
        assert torch.allclose(info["scaled_entropy"][ok], ref[ok], rtol=1e-3, atol=1e-2)


def test_squashed_entropy_counts_only_the_tasks_own_action_dims():
    facts = T.task_set_facts("mt30")
    m = build(["task=mt30", "model_size=1", "entropy=squashed"], obs=facts["obs_dim"], act=facts["action_dim"],
              action_dims=facts["action_dims"], meta=False)
    task = torch.full((32,), 6)  # acrobot-swingup: 1 of the 6 action dims
    torch.manual_seed(2)
    action, info = m.pi(torch.rand(32, m.cfg.latent_dim), task)
    assert torch.all(action[:, 1:] == 0)
    torch.manual_seed(2)
    z = torch.rand(32, m.cfg.latent_dim)
    mean, raw = m.pi_net(m._with_task(z, task)).chunk(2, dim=-1)
    log_std = (m.cfg.log_std_min + 0.5 * (m.cfg.log_std_max - m.cfg.log_std_min) * (torch.tanh(raw) + 1))[:, :1]
    eps = torch.randn_like(mean)[:, :1]
    pre = mean[:, :1] + eps * log_std.exp()
    expected = -((-0.5 * eps.pow(2) - log_std - 0.9189385175704956)
                 - torch.log(torch.relu(1 - torch.tanh(pre).pow(2)) + 1e-6))
    assert torch.allclose(info["scaled_entropy"], expected, rtol=1e-4, atol=1e-4)
