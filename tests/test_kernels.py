"""The fused C++ LayerNorm + Mish and LayerNorm + SimNorm kernels and the pixel shift (tdmpc2.kernels) against
the plain torch code: forward and backward in float32 (to ~1e-6) and bfloat16 (to bf16 rounding), both group
layouts, row lengths that are not a multiple of the vector width, dropout with the documented hash mask, and whole
agents (plan and update) eagerly and compiled."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tdmpc2 import kernels
from tdmpc2.agent import TDMPC2, Batch
from tdmpc2.config import parse_overrides
from tdmpc2.envs import EnvSpec

from .conftest import tiny_overrides

pytestmark = pytest.mark.skipif(not kernels.available(), reason="the C++ kernels do not build here")

SPEC = EnvSpec(task="cartpole-swingup", domain="dmcontrol", obs_shape=(5,), action_dim=1, episode_length=500)


def reference(x, w, b, mask=None, p=0.0, xb=None):
    """mish(layer_norm((x + xb) * mask / (1 - p)) * w + b) per group, float32 math: x (G, R, D), w/b/xb (G, D)."""
    x = x.float()
    if xb is not None:
        x = x + xb.unsqueeze(1)
    if mask is not None:
        x = x * mask / (1 - p)
    return F.mish(F.layer_norm(x, (x.shape[-1],)) * w.unsqueeze(1) + b.unsqueeze(1))


def hash_mask(shape, seed: int, p: float, groups_first: bool = True) -> torch.Tensor:
    """The kernel's dropout mask written out (lowbias32 of the flat element index, keyed by the seed's halves)."""
    n = int(np.prod(shape))
    c = np.arange(n, dtype=np.uint64)
    s = np.uint64(seed % 2**64)
    k0, k1 = np.uint32(s & np.uint64(0xFFFFFFFF)), np.uint32(s >> np.uint64(32))

    def h(x):
        x = x ^ (x >> np.uint32(16))
        x = x * np.uint32(0x7FEB352D)
        x = x ^ (x >> np.uint32(15))
        x = x * np.uint32(0x846CA68B)
        return x ^ (x >> np.uint32(16))

    with np.errstate(over="ignore"):
        lo, hi = (c & np.uint64(0xFFFFFFFF)).astype(np.uint32), (c >> np.uint64(32)).astype(np.uint32)
        u = h(h(lo ^ k0) ^ (k1 + hi * np.uint32(0x9E3779B9)))
    keep = u >= np.uint32(min(p * 2**32, 2**32 - 1))
    return torch.from_numpy(keep.reshape(shape).astype(np.float32))


def rel_err(a, b):
    return ((a.float() - b.float()).abs().max() / b.float().abs().max().clamp_min(1e-12)).item()


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 5e-6), (torch.bfloat16, 2e-2)])
@pytest.mark.parametrize("G,R,D,groups_first", [(1, 37, 384, True), (3, 20, 100, True), (2, 11, 48, False)])
@pytest.mark.parametrize("with_x_bias", [False, True])
def test_forward_backward_match_torch(dtype, tol, G, R, D, groups_first, with_x_bias):
    torch.manual_seed(0)
    shape = (G, R, D) if groups_first else (R, G, D)
    x = (torch.randn(shape) * 3 + 1).to(dtype).requires_grad_()
    w, b, xb = (torch.randn(G, D).requires_grad_() for _ in range(3))
    view = lambda t: t if groups_first else t.transpose(0, 1)  # the kernel's (G, R, D) view (strided rows)
    y = kernels.ln_mish(view(x), w, b, x_bias=xb if with_x_bias else None)
    assert y.dtype == dtype and y.shape == (G, R, D)
    x2, w2, b2, xb2 = (t.detach().float().clone().requires_grad_() for t in (x, w, b, xb))
    y2 = reference(view(x2), w2, b2, xb=xb2 if with_x_bias else None)
    assert rel_err(y, y2) < tol
    gy = torch.randn(G, R, D)
    (y.float() * gy).sum().backward()
    (y2 * gy.to(dtype).float()).sum().backward()
    pairs = [(x.grad, x2.grad), (w.grad, w2.grad), (b.grad, b2.grad)] + ([(xb.grad, xb2.grad)] if with_x_bias else [])
    for got, want in pairs:
        assert rel_err(got, want) < 2 * tol
    assert with_x_bias or xb.grad is None


def simnorm_reference(x, w, b, group, xb=None):
    """softmax over groups of ``group`` of layer_norm(x + xb) * w + b, float32 math: x (G, R, D), w/b/xb (G, D)."""
    x = x.float()
    if xb is not None:
        x = x + xb.unsqueeze(1)
    v = F.layer_norm(x, (x.shape[-1],)) * w.unsqueeze(1) + b.unsqueeze(1)
    return F.softmax(v.view(*v.shape[:-1], -1, group), dim=-1).view(v.shape)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 5e-6), (torch.bfloat16, 2e-2)])
@pytest.mark.parametrize("G,R,D,group,groups_first", [
    (1, 37, 128, 8, True), (2, 20, 512, 8, False), (1, 9, 40, 8, True), (1, 7, 48, 4, True), (2, 6, 32, 16, True),
])
@pytest.mark.parametrize("with_x_bias", [False, True])
def test_simnorm_kernel_matches_torch(dtype, tol, G, R, D, group, groups_first, with_x_bias):
    """ln_simnorm: float32 output for float32 and bf16 inputs; the default group of 8 (vectorised, with a scalar
    tail when D is not a multiple of 16) and other group sizes (scalar)."""
    torch.manual_seed(1)
    shape = (G, R, D) if groups_first else (R, G, D)
    x = (torch.randn(shape) * 3 + 1).to(dtype).requires_grad_()
    w = (torch.randn(G, D) * 0.5 + 1).requires_grad_()
    b, xb = (torch.randn(G, D).requires_grad_() for _ in range(2))
    view = lambda t: t if groups_first else t.transpose(0, 1)
    y = kernels.ln_simnorm(view(x), w, b, group, x_bias=xb if with_x_bias else None)
    assert y.dtype == torch.float32 and y.shape == (G, R, D)
    x2, w2, b2, xb2 = (t.detach().float().clone().requires_grad_() for t in (x, w, b, xb))
    y2 = simnorm_reference(view(x2), w2, b2, group, xb=xb2 if with_x_bias else None)
    assert (y - y2).abs().max().item() < 3e-6  # float32 math on the same (rounded) inputs
    assert torch.allclose(y.view(G, R, -1, group).sum(-1), torch.ones(()), atol=1e-6)
    gy = torch.randn(G, R, D)
    (y * gy).sum().backward()
    (y2 * gy).sum().backward()
    pairs = [(x.grad, x2.grad), (w.grad, w2.grad), (b.grad, b2.grad)] + ([(xb.grad, xb2.grad)] if with_x_bias else [])
    for got, want in pairs:
        assert rel_err(got, want) < tol


def test_fused_model_uses_both_kernels(monkeypatch):
    """With fused kernels on, every hidden layer goes through ln_mish and the latent outputs (encoder, dynamics)
    through ln_simnorm."""
    from tdmpc2 import nn as tnn
    from tdmpc2.world_model import WorldModel

    calls = {"ln_mish": 0, "ln_simnorm": 0}
    for name in calls:
        fn = getattr(kernels, name)
        monkeypatch.setattr(tnn.kernels, name, lambda *a, _fn=fn, _n=name, **k: calls.__setitem__(_n, calls[_n] + 1)
                            or _fn(*a, **k))
    cfg = parse_overrides(tiny_overrides())
    model = WorldModel(cfg, (5,), 1).eval()
    model.set_fused_kernels(True)
    with torch.no_grad():
        z = model.encode(torch.randn(4, 5))
        model.next(z, torch.zeros(4, 1))
    # encoder: num_enc_layers - 1 hidden layers (at least one) and its output; dynamics: two hidden layers, output
    assert calls == {"ln_mish": max(cfg.num_enc_layers - 1, 1) + 2, "ln_simnorm": 2}


def torch_shift(x: torch.Tensor, shifts: torch.Tensor, pad: int) -> torch.Tensor:
    """Replicate padding, then per image the crop at (sy, sx): the definition of the shift, written plainly."""
    xp = F.pad(x.float(), (pad,) * 4, mode="replicate")
    h, w = x.shape[-2:]
    return torch.stack([xp[i, :, sy:sy + h, sx:sx + w] for i, (sx, sy) in enumerate(shifts.tolist())])


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
@pytest.mark.parametrize("shape,pad", [((20, 9, 64, 64), 3), ((7, 3, 5, 11), 4), ((3, 2, 4, 4), 6)])
def test_shift_crop_equals_replicate_pad_and_crop(dtype, shape, pad):
    """Every shift in [0, 2 pad] on both axes (images smaller than the pad included): the pixels equal replicate
    padding then cropping, bit for bit, in the input's dtype."""
    torch.manual_seed(0)
    x = torch.randint(0, 256, shape, dtype=torch.uint8).to(dtype)
    n = shape[0]
    grid = torch.cartesian_prod(torch.arange(2 * pad + 1), torch.arange(2 * pad + 1))  # all (sx, sy)
    shifts = grid[torch.arange(n) % len(grid)] if n < len(grid) else grid.repeat(n // len(grid) + 1, 1)[:n]
    for s in (shifts, grid[torch.randperm(len(grid))[:1]].expand(n, 2)):
        out = kernels.shift_crop(x, s, pad)
        assert out.dtype == dtype and out.shape == x.shape and out.is_contiguous()
        assert torch.equal(out.float(), torch_shift(x, s, pad))
    with pytest.raises(RuntimeError, match="shifts must lie"):
        kernels.shift_crop(x, torch.full((n, 2), 2 * pad + 1), pad)


def test_shift_aug_fused_equals_torch_for_the_same_draws():
    """ShiftAug on the fused path draws the same shifts and gives the same pixels (uint8, converted later by
    PixelPreprocess) as the torch path; the whole pixel encoder then gives the same latents."""
    from tdmpc2.nn import ShiftAug, conv_encoder

    x = torch.randint(0, 256, (6, 9, 64, 64), dtype=torch.uint8)
    plain, fused = ShiftAug(), ShiftAug()
    fused.fused = True
    torch.manual_seed(4)
    a = plain(x)
    torch.manual_seed(4)
    b = fused(x)
    assert b.dtype == torch.uint8 and torch.equal(a, b.float())
    enc = conv_encoder((9, 64, 64), 8, 8)
    torch.manual_seed(5)
    za = enc(x)
    enc[0].fused = True
    torch.manual_seed(5)
    zb = enc(x)
    assert torch.equal(za, zb)


@pytest.mark.slow  # torch.compile
def test_shift_crop_compiles_without_graph_breaks():
    """The shift op inside a compiled pixel encoder: no graph break, the same pixels as eager for given shifts."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    x = torch.randint(0, 256, (4, 9, 64, 64), dtype=torch.uint8)
    shifts = torch.tensor([[0, 6], [3, 3], [6, 0], [1, 5]])
    f = torch.compile(lambda v, s: kernels.shift_crop(v, s, 3).float().div(255.0).sub(0.5), fullgraph=True)
    assert torch.equal(f(x, shifts), torch_shift(x, shifts, 3).div(255.0).sub(0.5))
    assert not counters["graph_break"]


def test_dropout_mask_is_the_documented_hash():
    torch.manual_seed(0)
    G, R, D, p, seed = 2, 50, 96, 0.1, -1234567890123
    x = torch.randn(G, R, D, requires_grad=True)
    w, b, xb = (torch.randn(G, D, requires_grad=True) for _ in range(3))
    seed_t = torch.tensor([seed])
    y = torch.ops.tdmpc2.ln_mish(x, xb, w, b, p, seed_t)
    mask = hash_mask((G, R, D), seed, p)
    assert abs(1 - mask.mean().item() - p) < 0.02  # Bernoulli(1 - p) keep rate
    x2, w2, b2, xb2 = (t.detach().clone().requires_grad_() for t in (x, w, b, xb))
    y2 = reference(x2, w2, b2, mask, p, xb=xb2)
    assert rel_err(y, y2) < 5e-6
    gy = torch.randn_like(y)
    gx, gw, gb, gxb = torch.ops.tdmpc2.ln_mish_backward(gy, x, xb, w, b, p, seed_t)
    (y2 * gy).sum().backward()
    for got, want in ((gx, x2.grad), (gw, w2.grad), (gb, b2.grad), (gxb, xb2.grad)):
        assert rel_err(got, want) < 1e-5
    assert (gx[mask == 0] == 0).all()  # dropped elements get no gradient
    # a new seed per call (drawn from torch's generator): different masks, reproducible under manual_seed
    torch.manual_seed(5)
    a = kernels.ln_mish(x, w, b, dropout=0.5)
    torch.manual_seed(5)
    assert torch.equal(a, kernels.ln_mish(x, w, b, dropout=0.5))
    assert not torch.equal(a, kernels.ln_mish(x, w, b, dropout=0.5))


def agent_pair(**extra):
    torch.manual_seed(0)
    plain = TDMPC2(parse_overrides(tiny_overrides(fused_kernels="false", **extra)), SPEC)
    fused = TDMPC2(parse_overrides(tiny_overrides(fused_kernels="true", **extra)), SPEC)
    for layer in (*plain.model.Qs.layers, plain.model.reward[-1]):  # non-zero heads
        torch.nn.init.normal_(layer.weight, std=0.05)
    fused.load_state_dict(plain.state_dict())
    assert fused.cfg.fused_kernels and not plain.cfg.fused_kernels
    return plain, fused


def batch(B=16):
    torch.manual_seed(2)
    return Batch(obs=torch.randn(4, B, 5), action=torch.rand(3, B, 1) * 2 - 1, reward=torch.rand(3, B, 1),
                 terminated=torch.zeros(3, B, 1))


def assert_same_update(ref, other, b, i, keys, rel, abs_):
    """One update of each agent from the same random state; the named metrics agree within rel/abs_."""
    torch.manual_seed(10 + i)
    m_ref = ref.update(b)
    torch.manual_seed(10 + i)
    m_other = other.update(b)
    for key in keys:
        assert m_other[key].item() == pytest.approx(m_ref[key].item(), rel=rel, abs=abs_), (i, key)


@pytest.mark.parametrize("episodic", ["false", "true"])
def test_fused_agent_matches_plain_eager(episodic):
    """dropout=0: the fused kernels change nothing but rounding (plan, losses, updated weights), also with the
    termination head of episodic tasks."""
    plain, fused = agent_pair(dropout=0, episodic=episodic)
    b, obs = batch(), torch.randn(1, 5)
    keys = ("consistency_loss", "reward_loss", "value_loss", "total_loss", "pi_loss")
    for i in range(2):
        assert_same_update(plain, fused, b, i, keys, rel=1e-4, abs_=1e-5)
        torch.manual_seed(20 + i)
        a_p = plain.act(obs, t0=i == 0)
        torch.manual_seed(20 + i)
        a_f = fused.act(obs, t0=i == 0)
        assert torch.allclose(a_f, a_p, atol=1e-4) and torch.allclose(fused.plan_mean, plain.plan_mean, atol=1e-4)
    for pp, pf in zip(plain.model.parameters(), fused.model.parameters(), strict=True):
        assert torch.allclose(pp, pf, atol=1e-5)


def test_fused_agent_with_dropout_trains():
    """With the paper's Q dropout (0.01) the update runs through the kernels' dropout and changes every component."""
    _, fused = agent_pair()
    assert fused.cfg.dropout > 0
    before = {k: v.clone() for k, v in fused.model.state_dict().items()}
    metrics = fused.update(batch())
    assert all(torch.isfinite(v).all() for v in metrics.values())
    after = fused.model.state_dict()
    for name in ("Qs.layers.0.weight", "Qs.layers.0.ln.weight", "dynamics.0.ln.bias", "pi_net.0.weight"):
        assert not torch.equal(before[name], after[name]), name


@pytest.mark.slow  # torch.compile
def test_fused_compiled_bf16_no_graph_breaks():
    """The CPU default (compile, bf16, fused kernels): close to float32 eager, no graph breaks, no recompiles."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    plain, fused = agent_pair(dropout=0, compile="true", dtype="bfloat16")
    ref, _ = agent_pair(dropout=0)
    ref.load_state_dict(plain.state_dict())
    b, obs = batch(), torch.randn(1, 5)
    for i in range(2):
        assert_same_update(ref, fused, b, i, ("consistency_loss", "reward_loss", "value_loss", "total_loss"),
                           rel=3e-2, abs_=1e-3)
        assert fused.act(obs, t0=i == 0).abs().max() <= 1
    assert not counters["graph_break"], dict(counters["graph_break"])
    assert counters["stats"]["unique_graphs"] <= 3, dict(counters["stats"])


@pytest.mark.parametrize("multitask", [False, True])
def test_fused_next_and_reward_equals_the_two_mlps(multitask):
    """Planning's two-member (dynamics, reward) ensemble computes the same as the two MLPs on their own."""
    from tdmpc2.world_model import WorldModel

    cfg = parse_overrides(tiny_overrides(**({"task": "mt30", "task_dim": 8} if multitask else {})))
    torch.manual_seed(0)
    model = WorldModel(cfg, (5,), 2, action_dims=[1, 2] if multitask else None).eval()
    torch.nn.init.normal_(model.reward[-1].weight, std=0.05)
    z, a = torch.randn(3, 7, cfg.latent_dim), torch.rand(3, 7, 2) * 2 - 1
    task = torch.tensor([0, 1, 1]).view(3, 1) if multitask else None
    with torch.no_grad():
        want = model.next(z, a, task), model.reward_value(z, a, task)
        assert model.paired_weights() is None  # fused kernels off
        model.set_fused_kernels(True)
        got = model.next_and_reward(z, a, task, model.paired_weights())
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape and torch.allclose(g, w, atol=1e-5)


@pytest.mark.slow  # a subprocess
def test_without_a_compiler_the_model_falls_back_to_torch(tmp_path):
    """No C++ compiler: one warning, fused_kernels=auto resolves to false, fused_kernels=true names the problem."""
    import subprocess
    import sys

    code = (
        "import torch; from tdmpc2 import kernels; from tdmpc2.agent import resolve_fast_path;"
        "from tdmpc2.config import parse_overrides\n"
        "assert not kernels.available()\n"
        "cfg = resolve_fast_path(parse_overrides(['task=cartpole-swingup', 'device=cpu']))\n"
        "assert cfg.compile and not cfg.fused_kernels\n"
        "try:\n"
        "    resolve_fast_path(parse_overrides(['task=cartpole-swingup', 'device=cpu', 'fused_kernels=true']))\n"
        "except RuntimeError as e:\n"
        "    assert 'could not be built' in str(e)\n"
        "else:\n"
        "    raise AssertionError('no error')\n"
    )
    env = {**__import__("os").environ, "CXX": "/bin/false", "TDMPC2_CACHE": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "not available" in proc.stderr


@pytest.mark.slow  # two C++ builds
@pytest.mark.skipif(__import__("platform").machine() not in ("x86_64", "AMD64"), reason="x86 compiler flags")
@pytest.mark.parametrize("flags,width", [("-mno-avx512f", 8), ("-mno-avx512f -mno-avx2 -mno-fma", 0)])
def test_avx2_and_scalar_builds_match(tmp_path, flags, width):
    """Built without AVX-512: the AVX2 path (8 lanes, most laptops) and the portable scalar loops give this
    machine's results (dropout mask included; bf16 outputs to one bf16 rounding); fused_kernels=auto uses the
    AVX2 path and leaves the scalar loops off (slower than inductor's code, BENCHMARKS.md)."""
    import subprocess
    import sys

    torch.manual_seed(0)
    x = torch.randn(2, 33, 40)
    w, b, xb = (torch.randn(2, 40) for _ in range(3))
    g = torch.randn(2, 33, 40)
    seed = torch.tensor([987654321])
    inputs = tmp_path / "inputs.pt"
    torch.save({"x": x, "w": w, "b": b, "xb": xb, "g": g, "seed": seed}, inputs)

    # The same ops on the same inputs in both builds (this process, and the portable build in a subprocess).
    compute = (
        "out = {'mish': ops.ln_mish(x, xb, w, b, 0.1, seed),\n"
        "       'mish_bwd': ops.ln_mish_backward(g, x, xb, w, b, 0.1, seed),\n"
        "       'mish_bf16': ops.ln_mish(x.bfloat16(), xb, w, b, 0.0, None),\n"
        "       'simnorm': ops.ln_simnorm(x, xb, w, b, 8),\n"
        "       'simnorm_bwd': ops.ln_simnorm_backward(g, x, xb, w, b, 8)}\n"
    )
    code = (
        "import torch; from tdmpc2 import kernels; from tdmpc2.agent import resolve_fast_path\n"
        "from tdmpc2.config import parse_overrides\n"
        f"assert kernels.available() and torch.ops.tdmpc2.vector_width() == {width}\n"
        "cfg = resolve_fast_path(parse_overrides(['task=cartpole-swingup', 'device=cpu']))\n"
        f"assert cfg.compile and cfg.fused_kernels == {width > 0}\n"
        f"d = torch.load({str(inputs)!r}); ops = torch.ops.tdmpc2; x, w, b, xb, g, seed = d.values()\n"
        + compute
        + f"torch.save(out, {str(tmp_path / 'out.pt')!r})\n"
    )
    env = {**__import__("os").environ, "TDMPC2_CXXFLAGS": flags, "TDMPC2_CACHE": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ns = {"ops": torch.ops.tdmpc2, "x": x, "w": w, "b": b, "xb": xb, "g": g, "seed": seed}
    exec(compute, ns)
    got, want = torch.load(tmp_path / "out.pt"), ns["out"]
    for key in want:
        for a, c in zip(*(t if isinstance(t, tuple) else (t,) for t in (got[key], want[key])), strict=True):
            tol = 2e-2 if a.dtype == torch.bfloat16 else 2e-5
            assert rel_err(a, c) < tol, key
