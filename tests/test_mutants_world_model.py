"""World-model behaviour that mutation testing showed untested (see docs/mutants.md): the pair of Q members drawn
by q_value, its defaults, the encoder's learning rate, multitask conditioning of every head, stacked pixel
observations, the fused planning step with non-zero biases, and the refusals. Expected values come from an
independent decode of the members' logits and from the log-probabilities written out by hand."""

import pytest
import torch
from torch import nn

from tdmpc2 import kernels
from tdmpc2 import world_model as wm
from tdmpc2.config import parse_overrides
from tdmpc2.world_model import WorldModel

from .conftest import tiny_overrides


def model(num_q=2, obs=5, act=2, action_dims=None, episodic=False, **extra):
    # q_dropout=reference: Q evaluations in eval mode are deterministic, so values can be compared across calls
    # (the default draws dropout masks in every Q evaluation: tests/test_breakage_core.py)
    extra.setdefault("q_dropout", "reference")
    cfg = parse_overrides(tiny_overrides(num_q=num_q, **extra))
    torch.manual_seed(0)
    m = WorldModel(cfg, (obs,), act, action_dims=action_dims, episodic=episodic).eval()
    # non-zero output layers, so that every member and head predicts a value of its own
    nn.init.normal_(m.Qs.layers[-1].weight, std=0.5)
    nn.init.normal_(m.reward[-1].weight, std=0.5)
    return m


def decode(logits, cfg):
    """symexp of the softmax-expected bin value, bins evenly spaced over [vmin, vmax]."""
    bins = torch.linspace(cfg.vmin, cfg.vmax, cfg.num_bins)
    x = (torch.softmax(logits, -1) * bins).sum(-1, keepdim=True)
    return torch.sign(x) * (torch.exp(x.abs()) - 1)


@pytest.mark.parametrize("num_q", [3, 5])
@pytest.mark.parametrize("reduce", ["min", "avg"])
def test_q_value_reduces_one_random_pair_of_members(num_q, reduce):
    """With more than two members q_value draws the pair torch.rand(num_q).argsort()[:2] and takes its min (or
    mean): replayed here from the same seed, against every member's decoded logits."""
    m = model(num_q)
    z, a = torch.rand(6, m.cfg.latent_dim), torch.rand(6, 2) * 2 - 1
    with torch.no_grad():
        every = decode(m.q_logits(z, a), m.cfg)  # (num_q, 6, 1)
        assert every.shape == (num_q, 6, 1)
        for seed in range(4):
            torch.manual_seed(seed)
            got = m.q_value(z, a, reduce=reduce)
            torch.manual_seed(seed)
            pair = every[torch.rand(num_q).argsort()[:2]]
            want = pair.min(0).values if reduce == "min" else pair.mean(0)
            assert got.shape == (6, 1) and torch.allclose(got, want, rtol=1e-5, atol=1e-6)
        # the default reduction is the min
        torch.manual_seed(7)
        got = m.q_value(z, a)
        torch.manual_seed(7)
        assert torch.allclose(got, every[torch.rand(num_q).argsort()[:2]].min(0).values, rtol=1e-5, atol=1e-6)


def test_q_value_with_two_members_uses_both_and_draws_nothing():
    """num_q=2: min / mean of both members, and the global RNG is not advanced (no pair is drawn)."""
    m = model(2)
    z, a = torch.rand(6, m.cfg.latent_dim), torch.rand(6, 2) * 2 - 1
    with torch.no_grad():
        every = decode(m.q_logits(z, a), m.cfg)
        torch.manual_seed(3)
        q_min, q_avg = m.q_value(z, a, reduce="min"), m.q_value(z, a, reduce="avg")
        after = torch.rand(4)
    torch.manual_seed(3)
    assert torch.equal(after, torch.rand(4))
    assert torch.allclose(q_min, every.min(0).values, rtol=1e-5, atol=1e-6)
    assert torch.allclose(q_avg, every.mean(0), rtol=1e-5, atol=1e-6)


def test_q_value_passes_gradients_to_the_q_weights_by_default():
    m = model(2)
    z, a = torch.rand(6, m.cfg.latent_dim), torch.rand(6, 2)
    m.q_value(z, a).sum().backward()
    assert m.Qs.layers[-1].weight.grad is not None and m.Qs.layers[-1].weight.grad.abs().sum() > 0
    m.zero_grad(set_to_none=True)
    z.requires_grad_(True)
    m.q_value(z, a, detach=True).sum().backward()
    assert m.Qs.layers[-1].weight.grad is None and z.grad is not None


def test_the_encoder_group_has_the_scaled_learning_rate():
    m = model(2)
    groups = m.param_groups(lr=2e-3, enc_lr_scale=0.25)
    assert groups[0]["lr"] == pytest.approx(5e-4)
    assert [set(map(id, g["params"])) for g in groups[:1]] == [set(map(id, m.encoder.parameters()))]
    assert all("lr" not in g for g in groups[1:])  # the optimizer's default lr


def test_multitask_heads_read_the_task_embedding():
    """Reward, termination, Q and policy of a multitask model depend on the task id through its embedding: a
    different embedding row changes each output, and a missing task id is refused."""
    m = model(2, act=2, action_dims=[1, 2], episodic=True, task="mt30", task_dim=8)
    nn.init.normal_(m.termination[-1].weight, std=0.5)
    z, a = torch.rand(4, m.cfg.latent_dim), torch.rand(4, 2)
    t0, t1 = torch.zeros(4, dtype=torch.long), torch.ones(4, dtype=torch.long)
    with torch.no_grad():
        heads = {
            "reward": lambda t: m.reward_value(z, a, t),
            "termination": lambda t: m.termination_logits(z, t),
            "q": lambda t: m.q_logits(z, a, t),
        }
        for name, f in heads.items():
            assert not torch.allclose(f(t0), f(t1)), name
        # the reward value is the decode of the task-conditioned logits
        assert torch.allclose(m.reward_value(z, a, t1), decode(m.reward_logits(z, a, t1), m.cfg), atol=1e-6)
        manual = m.termination(torch.cat([z, m.task_emb(t1)], -1))
        assert torch.allclose(m.termination_logits(z, t1), manual, atol=1e-6)
        for f in (lambda: m.reward_value(z, a), lambda: m.termination_logits(z)):
            with pytest.raises(ValueError) as e:
                f()
            assert str(e.value) == "a multitask world model needs task ids"


def test_termination_head_refusal_names_the_setting():
    m = model(2)
    with pytest.raises(RuntimeError) as e:
        m.termination_logits(torch.zeros(1, m.cfg.latent_dim))
    assert str(e.value) == "the termination head exists only with episodic=true"


def test_fused_kernels_refusal_when_they_do_not_build(monkeypatch):
    m = model(2)
    monkeypatch.setattr(wm.kernels, "available", lambda: False)
    with pytest.raises(RuntimeError) as e:
        m.set_fused_kernels(True)
    assert str(e.value) == "the fused C++ kernels could not be built (see the warning above)"
    m.set_fused_kernels(False)  # switching them off needs no build
    assert all(not getattr(x, "fused", False) for x in m.modules())


@pytest.mark.skipif(not kernels.available(), reason="the C++ kernels do not build here")
def test_set_fused_kernels_sets_a_bool_on_every_normed_and_ensemble_layer():
    from tdmpc2.nn import EnsembleLinear, NormedLinear

    m = model(2)
    layers = [x for x in m.modules() if isinstance(x, NormedLinear | EnsembleLinear)]
    m.set_fused_kernels(True)
    assert layers and all(x.fused is True for x in layers)
    m.set_fused_kernels(False)
    assert all(x.fused is False for x in layers)


def test_stacked_pixel_observations_encode_like_each_frame_stack_alone():
    """(T, B, C, H, W) observations: the leading dims are flattened for the conv encoder and restored. Each
    channel is one grey level, so the encoder's random shift (replicate padding) leaves the images as they are."""
    cfg = parse_overrides(tiny_overrides(obs="rgb", num_channels=1, latent_dim=16, simnorm_dim=8))
    torch.manual_seed(0)
    m = WorldModel(cfg, (3, 64, 64), 1).eval()
    obs = torch.randint(0, 255, (2, 3, 3, 1, 1), dtype=torch.uint8).expand(2, 3, 3, 64, 64).contiguous()
    with torch.no_grad():
        z = m.encode(obs)
        assert z.shape == (2, 3, cfg.latent_dim)
        for t in range(2):
            assert torch.allclose(z[t], m.encode(obs[t]), atol=1e-6)


def test_layer_check_names_the_layer_and_both_types():
    m = model(2)
    assert wm._layer(m.reward, -1, nn.Linear) is m.reward[-1]
    with pytest.raises(TypeError) as e:
        wm._layer(m.reward, 0, nn.Embedding)
    assert str(e.value) == f"layer 0 is a {type(m.reward[0]).__name__}, expected a Embedding"


@pytest.mark.parametrize("q_dropout", ["reference", "paper"])
def test_flags_target_mode_and_the_unsaved_bins(q_dropout):
    """A fresh model: the flags as given, the model itself in training mode, target Qs in eval mode (no dropout: two
    calls agree) with q_dropout=reference and in training mode (dropout in TD targets) with q_dropout=paper; the
    bins are not part of the state dict (they follow from the config)."""
    cfg = parse_overrides(tiny_overrides(dropout=0.5, q_dropout=q_dropout))
    m = WorldModel(cfg, (5,), 2, episodic=True)
    assert m.episodic is True and m.training and m.target_Qs.training is (q_dropout == "paper")
    assert model(2).episodic is False
    z, a = torch.rand(4, cfg.latent_dim), torch.rand(4, 2)
    nn.init.normal_(m.target_Qs.layers[-1].weight, std=0.5)
    with torch.no_grad():
        same = torch.equal(m.q_logits(z, a, target=True), m.q_logits(z, a, target=True))
    assert same is (q_dropout == "reference")
    assert "bins" not in m.state_dict() and m.bins.shape == (cfg.num_bins,)


def test_component_sizes_of_an_episodic_model_count_the_termination_head():
    m = model(2, episodic=True)
    sizes = m.component_sizes()
    assert sizes["termination"] == sum(p.numel() for p in m.termination.parameters())
    learnable = sum(p.numel() for n, p in m.named_parameters() if not n.startswith("target_Qs."))
    assert sizes["total"] == learnable


def test_a_single_task_model_has_no_task_dims_even_when_finetuning_from_a_set():
    cfg = parse_overrides(tiny_overrides(finetune_set="mt30"))
    assert cfg.effective_task_dim > 0
    m = WorldModel(cfg, (5,), 1)
    assert m.task_dim == 0 and m.encoder[0].in_features == 5
    assert m.encode(torch.zeros(3, 5)).shape == (3, cfg.latent_dim)


def test_the_task_embedding_takes_the_dtype_of_its_input():
    m = model(2, act=2, action_dims=[1, 2], task="mt30", task_dim=8)
    x = torch.rand(4, 5, dtype=torch.bfloat16)
    out = m._with_task(x, torch.zeros(4, dtype=torch.long))
    assert out.dtype == torch.bfloat16 and out.shape == (4, 5 + m.task_dim)


def _by_hand(m, z, task=None):
    """pre-squash Gaussian log-prob (over all A dims), the tanh Jacobian term (active dims) and the active dims of
    each row, for the sample pi draws (call after the same torch.manual_seed)."""
    x = z if task is None else torch.cat([z, m.task_emb(task).expand(*z.shape[:-1], -1)], -1)
    mean, raw = m.pi_net(x).chunk(2, dim=-1)
    log_std = m.cfg.log_std_min + 0.5 * (m.cfg.log_std_max - m.cfg.log_std_min) * (torch.tanh(raw) + 1)
    mask = torch.ones_like(mean) if task is None else m.action_masks[task].expand_as(mean)
    eps = torch.randn_like(mean) * mask
    pre = (mean + eps * log_std.exp()) * mask
    c = 0.9189385175704956
    # masked dims have eps = log_std = 0 and still add -ln(sqrt(2 pi)) each to the Gaussian log-prob
    gauss = ((-0.5 * eps.pow(2) - log_std) * mask - c).sum(-1, keepdim=True)
    jac = (torch.log(torch.relu(1 - torch.tanh(pre).pow(2)) + 1e-6) * mask).sum(-1, keepdim=True)
    return gauss, jac, mask.sum(-1, keepdim=True)


def test_policy_entropy_is_minus_the_squashed_log_prob():
    m = model(2, act=3)
    nn.init.normal_(m.pi_net[-1].weight, std=0.5)
    z = torch.rand(16, m.cfg.latent_dim)
    with torch.no_grad():
        torch.manual_seed(1)
        _, info = m.pi(z)
        torch.manual_seed(1)
        gauss, jac, _ = _by_hand(m, z)
    assert torch.allclose(info["entropy"], -(gauss - jac), rtol=1e-4, atol=1e-4)


def test_planning_shaped_multitask_policy_scales_the_entropy_by_each_rows_dims():
    """z (N, S, L) with task ids (N, 1), as in planning: the reference entropy term is -A_row * (pre-squash
    log-prob) with A_row the row's active action dims (1 or 2 here)."""
    m = model(2, act=2, action_dims=[1, 2], task="mt30", task_dim=8, entropy="reference")
    nn.init.normal_(m.pi_net[-1].weight, std=0.5)
    z, task = torch.rand(2, 5, m.cfg.latent_dim), torch.tensor([[0], [1]])
    with torch.no_grad():
        torch.manual_seed(1)
        _, info = m.pi(z, task)
        torch.manual_seed(1)
        gauss, _, dims = _by_hand(m, z, task)
    assert info["scaled_entropy"].shape == (2, 5, 1)
    assert dims[:, 0, 0].tolist() == [1.0, 2.0]
    assert torch.allclose(info["scaled_entropy"], -dims * gauss, rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(not kernels.available(), reason="the C++ kernels do not build here")
def test_paired_planning_step_with_trained_biases_equals_the_two_mlps():
    """With fused kernels on, paired_weights gives the stacked weights (not None), and next_and_reward with them
    equals next / reward_value also when the first two layers have non-zero biases and LayerNorm affine weights
    (a trained model's: the initial biases are zero)."""
    m = model(2)
    torch.manual_seed(1)
    for net in (m.dynamics, m.reward):
        for p in net.parameters():
            nn.init.normal_(p, std=0.3)
    z, a = torch.rand(3, 7, m.cfg.latent_dim), torch.rand(3, 7, 2) * 2 - 1
    with torch.no_grad():
        want = m.next(z, a), m.reward_value(z, a)
        m.set_fused_kernels(True)
        paired = m.paired_weights()
        assert paired is not None and set(paired) == {"w1", "xb1", "g1", "b1", "w2", "xb2", "g2", "b2"}
        got = m.next_and_reward(z, a, None, paired)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape and torch.allclose(g, w, rtol=1e-4, atol=1e-5)
