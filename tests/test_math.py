"""Reference tests of the pure math (spec §2.2 worked values)."""

import math

import torch

from tdmpc2 import math as tm

K, VMIN, VMAX = 101, -10.0, 10.0


def test_symlog_symexp_round_trip():
    x = torch.tensor([-1e4, -3.5, -1.0, 0.0, 0.3, 1.0, 42.0, 2e4])
    assert torch.allclose(tm.symexp(tm.symlog(x)), x, rtol=1e-5)


def test_two_hot_worked_examples():
    th = tm.two_hot(torch.tensor([[0.0], [1.0], [1e6]]), K, VMIN, VMAX)
    assert th[0, 50] == 1 and th[0].sum() == 1
    assert torch.isclose(th[1, 53], torch.tensor(0.534), atol=1e-3)
    assert torch.isclose(th[1, 54], torch.tensor(0.466), atol=1e-3)
    assert th[1].nonzero().flatten().tolist() == [53, 54]
    assert th[2, 100] == 1 and th[2].sum() == 1


def test_two_hot_round_trip_through_logits():
    bins = tm.bin_values(K, VMIN, VMAX)
    x = torch.linspace(-500, 500, 257).unsqueeze(-1)
    probs = tm.two_hot(x, K, VMIN, VMAX)
    # Decoding the (log of the) two-hot distribution recovers the value exactly up to float error.
    decoded = tm.two_hot_inv(torch.log(probs.clamp_min(1e-30)), bins)
    assert torch.allclose(decoded, x, rtol=1e-4, atol=1e-4)


def test_soft_ce_of_uniform_logits_is_log_k():
    loss = tm.soft_ce(torch.zeros(7, K), torch.randn(7, 1), K, VMIN, VMAX)
    assert torch.allclose(loss, torch.full((7, 1), math.log(K)), atol=1e-5)


def test_gaussian_logprob_matches_torch_distributions():
    mean, log_std = torch.randn(5, 3), torch.randn(5, 3) * 0.3
    eps = torch.randn(5, 3)
    x = mean + eps * log_std.exp()
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(x).sum(-1, keepdim=True)
    assert torch.allclose(tm.gaussian_logprob(eps, log_std), ref, atol=1e-5)


def test_squash_log_prob_correction():
    mean, a = torch.zeros(1, 2), torch.full((1, 2), 0.5)
    _, sq, lp = tm.squash(mean, a, torch.zeros(1, 1))
    expected = -torch.log(1 - torch.tanh(torch.tensor(0.5)) ** 2 + 1e-6) * 2
    assert torch.allclose(sq, torch.tanh(a)) and torch.allclose(lp, expected.view(1, 1), atol=1e-6)


def test_log_std_range_and_init_value():
    raw = torch.tensor([-1e3, 0.0, 1e3])
    out = tm.log_std_from_raw(raw, -10.0, 2.0)
    assert torch.allclose(out, torch.tensor([-10.0, -4.0, 2.0]))


def test_gumbel_argmax_is_proportional():
    g = torch.Generator().manual_seed(0)
    w = torch.tensor([0.1, 0.6, 0.3]).log().expand(20000, 3)
    counts = torch.bincount(tm.gumbel_argmax(w, generator=g), minlength=3).float() / 20000
    assert torch.allclose(counts, torch.tensor([0.1, 0.6, 0.3]), atol=0.02)
