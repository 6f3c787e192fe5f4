"""Edge cases of the pure math that mutation testing showed untested (see docs/mutants.md).

Expected values are computed in float64 with Python's math module, independently of the code under test.
Tolerances: float32 results are about 1e-6 relative per operation; float64 inputs are compared at 1e-12.
"""

import math

import torch

from tdmpc2 import math as tm

K, VMIN, VMAX = 101, -10.0, 10.0
BIN = (VMAX - VMIN) / (K - 1)  # 0.2


def two_hot_by_hand(x: float) -> list[float]:
    """Two-hot weights of scalar x over the K bins, from the definition (float64)."""
    s = min(max(math.copysign(math.log1p(abs(x)), x), VMIN), VMAX)
    pos = (s - VMIN) / BIN
    lo = min(math.floor(pos), K - 1)
    out = [0.0] * K
    out[lo] += 1 - (pos - lo)
    if lo + 1 < K:
        out[lo + 1] += pos - lo
    return out


def test_two_hot_below_the_range_is_one_hot_at_the_first_bin():
    """symlog(-1e6) = -13.8 < vmin is clamped to vmin: weight 1 at bin 0 (no negative or > 1 weights)."""
    th = tm.two_hot(torch.tensor([[-1e6]]), K, VMIN, VMAX)
    expected = torch.zeros(1, K)
    expected[0, 0] = 1.0
    torch.testing.assert_close(th, expected, atol=0, rtol=0)


def test_two_hot_inside_the_first_bin_interval():
    """symlog = -9.9 lies halfway between bins 0 and 1: weights 0.5 and 0.5. float32: s carries ~1e-6 absolute
    error, pos = (s + 10) / 0.2 five times that."""
    x = -math.expm1(9.9)
    th = tm.two_hot(torch.tensor([[x]]), K, VMIN, VMAX)
    assert th[0].nonzero().flatten().tolist() == [0, 1]
    torch.testing.assert_close(th[0, :2], torch.tensor([0.5, 0.5]), atol=2e-5, rtol=0)


def test_two_hot_of_nan_puts_the_nan_into_bins_0_and_1():
    """A NaN scalar indexes bin 0 (so the scatter cannot go out of range) and its NaN weight reaches the loss."""
    th = tm.two_hot(torch.tensor([[float("nan")]]), K, VMIN, VMAX)[0]
    assert th[:2].isnan().all()
    assert torch.equal(th[2:], torch.zeros(K - 2))


def test_two_hot_keeps_leading_dims_and_dtype():
    """(2, 3, 1) float64 scalars -> (2, 3, K) float64 weights equal to the hand computation per scalar."""
    xs = [[-50.0, -1.0, 0.0], [0.3, 7.0, 1e5]]
    th = tm.two_hot(torch.tensor(xs, dtype=torch.float64).unsqueeze(-1), K, VMIN, VMAX)
    assert th.shape == (2, 3, K) and th.dtype == torch.float64
    expected = torch.tensor([[two_hot_by_hand(x) for x in row] for row in xs], dtype=torch.float64)
    torch.testing.assert_close(th, expected, atol=1e-12, rtol=0)


def test_outputs_are_created_on_the_inputs_device():
    """The meta device stands in for an accelerator: a tensor made on the default device (CPU) would show."""
    meta = torch.device("meta")
    assert tm.two_hot(torch.zeros(4, 1, device=meta), K, VMIN, VMAX).device == meta
    assert tm.bin_values(K, VMIN, VMAX, device=meta).device == meta
    assert tm.gumbel_argmax(torch.zeros(3, 5, device=meta)).device == meta


def logits_3d() -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.randn(2, 3, K, generator=g) * 2


def test_two_hot_inv_decodes_along_the_last_dim_of_3d_logits():
    """symexp of the softmax-expected bin, per (i, j) row of (2, 3, K) logits, computed in float64 by hand."""
    logits = logits_3d()
    out = tm.two_hot_inv(logits, tm.bin_values(K, VMIN, VMAX))
    assert out.shape == (2, 3, 1)
    bins = [VMIN + BIN * k for k in range(K)]
    for i in range(2):
        for j in range(3):
            row = logits[i, j].double().tolist()
            m = max(row)
            w = [math.exp(v - m) for v in row]
            s = sum(wk * b for wk, b in zip(w, bins, strict=True)) / sum(w)
            expected = math.copysign(math.expm1(abs(s)), s)
            assert math.isclose(out[i, j, 0].item(), expected, rel_tol=1e-5), (i, j)  # float32 softmax and exp


def test_soft_ce_along_the_last_dim_of_3d_logits():
    """-sum_k two_hot(y)_k log softmax(l)_k per (i, j) of (2, 3, K) logits, (2, 3, 1) losses, in float64."""
    logits = logits_3d()
    ys = [[0.0, 1.0, -3.0], [12.0, -0.4, 100.0]]
    loss = tm.soft_ce(logits, torch.tensor(ys).unsqueeze(-1), K, VMIN, VMAX)
    assert loss.shape == (2, 3, 1)
    for i in range(2):
        for j in range(3):
            row = logits[i, j].double().tolist()
            m = max(row)
            lse = m + math.log(sum(math.exp(v - m) for v in row))
            expected = -sum(w * (v - lse) for w, v in zip(two_hot_by_hand(ys[i][j]), row, strict=True))
            assert math.isclose(loss[i, j, 0].item(), expected, rel_tol=1e-5), (i, j)


def test_gaussian_logprob_sums_the_last_dim_of_3d_input():
    g = torch.Generator().manual_seed(1)
    eps, log_std = torch.randn(2, 3, 4, generator=g), torch.randn(2, 3, 4, generator=g) * 0.5
    lp = tm.gaussian_logprob(eps, log_std)
    assert lp.shape == (2, 3, 1)
    for i in range(2):
        for j in range(3):
            expected = sum(-0.5 * e * e - s - 0.5 * math.log(2 * math.pi)
                           for e, s in zip(eps[i, j].tolist(), log_std[i, j].tolist(), strict=True))
            assert math.isclose(lp[i, j, 0].item(), expected, rel_tol=1e-6, abs_tol=1e-5), (i, j)


def test_squash_returns_the_squashed_mean_and_a_per_row_correction():
    """(2, 3, 2) inputs. Row [0, 0] saturates: tanh(20) rounds to 1.0 in float32, so 1 - a^2 = 0 and each dim's
    correction is -log(1e-6) exactly; the other rows use -log(1 - tanh(a)^2 + 1e-6) per dim (float64 by hand)."""
    g = torch.Generator().manual_seed(2)
    mean = torch.randn(2, 3, 2, generator=g)
    action = torch.randn(2, 3, 2, generator=g)
    action[0, 0] = 20.0
    log_prob = torch.randn(2, 3, 1, generator=g)
    m, a, lp = tm.squash(mean, action, log_prob)
    torch.testing.assert_close(m, torch.tanh(mean), atol=0, rtol=0)
    torch.testing.assert_close(a, torch.tanh(action), atol=0, rtol=0)
    assert lp.shape == (2, 3, 1)
    assert math.isclose(lp[0, 0, 0].item(), log_prob[0, 0, 0].item() - 2 * math.log(1e-6), rel_tol=1e-6)
    for i in range(2):
        for j in range(3):
            if (i, j) == (0, 0):
                continue
            corr = sum(math.log(1 - math.tanh(v) ** 2 + 1e-6) for v in action[i, j].tolist())
            expected = log_prob[i, j, 0].item() - corr
            assert math.isclose(lp[i, j, 0].item(), expected, rel_tol=1e-5, abs_tol=1e-5), (i, j)


def test_gumbel_argmax_draws_from_the_given_generator_only():
    """The index is argmax(log w - log(-log u)) with u the generator's next uniforms, and the global RNG is not
    used: two draws from identically seeded generators agree whatever the global seed."""
    lw = torch.tensor([0.1, 0.6, 0.3]).log().expand(500, 3)
    u = torch.rand(500, 3, generator=torch.Generator().manual_seed(7)).clamp(1e-20, 1.0)
    expected = (lw - torch.log(-torch.log(u))).argmax(-1)
    draws = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        state = torch.get_rng_state()
        draws.append(tm.gumbel_argmax(lw, generator=torch.Generator().manual_seed(7)))
        assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(draws[0], expected) and torch.equal(draws[1], expected)
