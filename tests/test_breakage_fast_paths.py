"""The bfloat16 fast path compared with float32 eager on the executed actions and on every loss, policy loss and
running scale included (not only on plan means). bf16 matmuls keep 8 mantissa bits: about 1e-2 relative."""

import pytest
import torch

from tdmpc2.agent import Batch

from .test_fast_paths import agents


def test_bf16_executed_actions_match_float32():
    """A planning problem with a clear optimum (large reward weights): the elites, and so the executed eval action
    (one elite's first step, not the mean), agree within bf16 rounding over several warm-started steps."""
    ref, fast = agents(num_samples=256, num_elites=32, iterations=4)
    obs = torch.randn(4, 5, generator=torch.Generator().manual_seed(4))
    for i in range(3):
        torch.manual_seed(30 + i)
        a_ref = ref.act(obs, t0=i == 0, eval_mode=True)
        torch.manual_seed(30 + i)
        a_fast = fast.act(obs, t0=i == 0, eval_mode=True)
        assert torch.allclose(a_fast, a_ref, atol=0.15), (i, a_fast, a_ref)


def test_bf16_policy_loss_and_scale_match_float32():
    ref, fast = agents()
    for agent in (ref, fast):  # a scale well above 1, so that dividing by it matters
        agent.scale.value.fill_(4.0)
    b = Batch(obs=torch.randn(4, 16, 5), action=torch.rand(3, 16, 1) * 2 - 1, reward=torch.rand(3, 16, 1),
              terminated=torch.zeros(3, 16, 1))
    for i in range(2):
        torch.manual_seed(40 + i)
        m_ref = ref.update(b)
        torch.manual_seed(40 + i)
        m_fast = fast.update(b)
        for key in ("pi_loss", "pi_scale", "pi_entropy", "total_loss"):
            assert m_fast[key].item() == pytest.approx(m_ref[key].item(), rel=3e-2, abs=1e-3), (i, key)
