"""Fast paths give the float32 eager results within stated tolerances (no timing here).

bfloat16 autocast keeps float32 master weights and computes matmuls in bf16 (8 mantissa bits), so outputs agree to
about 1e-2 relative; the algebraic Mish used under torch.compile agrees with ATen's to 1e-6.
"""

import pytest
import torch
import torch.nn.functional as F

from tdmpc2.agent import TDMPC2, Batch
from tdmpc2.config import parse_overrides
from tdmpc2.envs import EnvSpec
from tdmpc2.nn import mish

from .conftest import tiny_overrides

SPEC = EnvSpec(task="cartpole-swingup", domain="dmcontrol", obs_shape=(5,), action_dim=1, episode_length=500)


def agents(**extra):
    # q_dropout=reference: no dropout masks in eval-mode Q evaluations, whose draws the two precisions would not share
    extra.setdefault("q_dropout", "reference")
    torch.manual_seed(0)
    ref = TDMPC2(parse_overrides(tiny_overrides(**extra)), SPEC)
    fast = TDMPC2(parse_overrides(tiny_overrides(dtype="bfloat16", **extra)), SPEC)
    fast.load_state_dict(ref.state_dict())
    for layer in (*ref.model.Qs.layers, ref.model.reward[-1]):  # non-zero heads, so values are not trivially 0
        torch.nn.init.normal_(layer.weight, std=0.05)
    fast.model.load_state_dict(ref.model.state_dict())
    return ref, fast


def test_algebraic_mish_matches_aten():
    x = torch.linspace(-60, 60, 200_001)
    compiled_form = x * (lambda n: n / (n + 2))(torch.exp(x.clamp(max=20)) * (torch.exp(x.clamp(max=20)) + 2))
    assert torch.allclose(compiled_form, F.mish(x), atol=1e-6, rtol=1e-6)
    assert torch.equal(mish(x), F.mish(x))  # eager path is ATen's


def test_bf16_world_model_matches_float32():
    ref, fast = agents()
    obs, a = torch.randn(64, 5), torch.rand(64, 1) * 2 - 1
    with torch.no_grad():
        z_ref = ref.model.encode(obs)
        with fast._autocast:
            z_fast = fast.model.encode(obs)
            r_fast = fast.model.reward_value(z_fast, a)
            q_fast = fast.model.q_logits(z_fast, a)
        r_ref, q_ref = ref.model.reward_value(z_ref, a), ref.model.q_logits(z_ref, a)
    assert torch.allclose(z_fast.float(), z_ref, atol=2e-2)
    assert torch.allclose(r_fast.float(), r_ref, atol=5e-2, rtol=5e-2)
    assert torch.allclose(q_fast.float(), q_ref, atol=5e-2)


def test_bf16_planner_matches_float32():
    ref, fast = agents(num_samples=256, num_elites=32, iterations=4)
    obs = torch.randn(1, 5)
    torch.manual_seed(1)
    a_ref = ref.act(obs, t0=True, eval_mode=True)
    torch.manual_seed(1)
    a_fast = fast.act(obs, t0=True, eval_mode=True)
    assert torch.allclose(ref.plan_mean, fast.plan_mean.float(), atol=0.15)
    assert a_fast.abs().max() <= 1 and a_ref.shape == a_fast.shape


def test_bf16_update_matches_float32():
    ref, fast = agents()
    torch.manual_seed(2)
    b = Batch(obs=torch.randn(4, 16, 5), action=torch.rand(3, 16, 1) * 2 - 1, reward=torch.rand(3, 16, 1),
              terminated=torch.zeros(3, 16, 1))
    torch.manual_seed(3)
    m_ref = ref.update(b)
    torch.manual_seed(3)
    m_fast = fast.update(b)
    for key in ("consistency_loss", "reward_loss", "value_loss", "total_loss"):
        assert m_fast[key].item() == pytest.approx(m_ref[key].item(), rel=3e-2, abs=1e-3), key
    w_ref, w_fast = ref.model.dynamics[0].weight, fast.model.dynamics[0].weight
    assert w_fast.dtype == torch.float32  # master weights stay float32
    assert torch.allclose(w_ref, w_fast, atol=1e-3)


@pytest.mark.slow  # torch.compile: minutes on a CPU
def test_compiled_update_and_plan_match_eager():
    """compile=true: the same losses, weights and plan as eager float32, with no graph breaks and no recompiles
    across calls (so the hot paths stay free of host syncs and Python branching on tensor values)."""
    from torch._dynamo.utils import counters
    from torch._inductor import config as inductor_config

    torch._dynamo.reset()
    counters.clear()
    torch.manual_seed(0)
    eager = TDMPC2(parse_overrides(tiny_overrides()), SPEC)
    # fused_kernels=false: the fused kernels draw their dropout masks differently (tested in test_kernels.py)
    comp = TDMPC2(parse_overrides(tiny_overrides(compile="true", fused_kernels="false")), SPEC)
    comp.load_state_dict(eager.state_dict())
    for layer in (*eager.model.Qs.layers, eager.model.reward[-1]):
        torch.nn.init.normal_(layer.weight, std=0.05)
    comp.model.load_state_dict(eager.model.state_dict())
    b = Batch(obs=torch.randn(4, 8, 5), action=torch.rand(3, 8, 1) * 2 - 1, reward=torch.rand(3, 8, 1),
              terminated=torch.zeros(3, 8, 1))
    obs = torch.randn(1, 5)
    # fallback_random: inductor draws random numbers with ATen's generator, so both paths see the same samples.
    with inductor_config.patch(fallback_random=True):
        for i in range(3):
            torch.manual_seed(10 + i)
            m_eager = eager.update(b)
            torch.manual_seed(10 + i)
            m_comp = comp.update(b)
            for key in ("consistency_loss", "reward_loss", "value_loss", "total_loss", "pi_loss", "pi_scale"):
                assert m_comp[key].item() == pytest.approx(m_eager[key].item(), rel=1e-4, abs=1e-5), (i, key)
            torch.manual_seed(20 + i)
            a_eager = eager.act(obs, t0=i == 0)
            torch.manual_seed(20 + i)
            a_comp = comp.act(obs, t0=i == 0)
            assert torch.allclose(a_comp, a_eager, atol=1e-4), i
            assert torch.allclose(comp.plan_mean, eager.plan_mean, atol=1e-4), i
    for pe, pc in zip(eager.model.parameters(), comp.model.parameters(), strict=True):
        assert torch.allclose(pe, pc, atol=1e-5)
    assert not counters["graph_break"], dict(counters["graph_break"])
    # t0 True then False is one tensor-valued input: no recompile (3 frames: model loss, pi loss, plan).
    assert counters["stats"]["unique_graphs"] <= 3, dict(counters["stats"])


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    torch.manual_seed(0)
    cpu = TDMPC2(parse_overrides(tiny_overrides()), SPEC)
    gpu = TDMPC2(parse_overrides(tiny_overrides(device="cuda")), SPEC)
    gpu.load_state_dict(cpu.state_dict())
    obs = torch.randn(8, 5)
    with torch.no_grad():
        z_cpu, z_gpu = cpu.model.encode(obs), gpu.model.encode(obs.cuda())
    assert torch.allclose(z_cpu, z_gpu.cpu(), atol=1e-4)
    b = Batch(obs=torch.randn(4, 16, 5), action=torch.rand(3, 16, 1), reward=torch.rand(3, 16, 1),
              terminated=torch.zeros(3, 16, 1))
    assert torch.isfinite(gpu.update(b)["total_loss"]).item()


@pytest.mark.gpu
@pytest.mark.slow  # compiles
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graphs_compile_path():
    """compile=true on CUDA (CUDA graphs): metrics of earlier updates and plan means stay valid across replays."""
    agent = TDMPC2(parse_overrides(tiny_overrides(device="cuda", compile="true")), SPEC)
    b = Batch(obs=torch.randn(4, 8, 5), action=torch.rand(3, 8, 1) * 2 - 1, reward=torch.rand(3, 8, 1),
              terminated=torch.zeros(3, 8, 1))
    kept = [agent.update(b) for _ in range(4)]
    means = []
    for i in range(4):
        a = agent.act(torch.randn(1, 5), t0=i == 0)
        assert a.abs().max() <= 1
        means.append(agent.plan_mean)
    assert all(torch.isfinite(m["total_loss"]).item() for m in kept)
    assert len({round(m["total_loss"].item(), 6) for m in kept}) > 1  # not all overwritten by the last replay
    assert all(torch.isfinite(m).all().item() for m in means)
