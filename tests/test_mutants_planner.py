"""Planner behaviour that mutation testing showed untested (see docs/mutants.md): the task ids, the fused
weights and the Q reduction reach every model call of the value estimate; episodic termination per task; the
device of the estimate; the num_q check of the uncertainty penalty.

The stub's outputs are simple functions of the task id, so the expected values are sums written out by hand.
"""

import dataclasses
import math

import pytest
import torch

from tdmpc2.config import parse_overrides
from tdmpc2.planner import MPPI

from .test_uncertainty import B, encode

PAIRED = {"w1": torch.zeros(1)}  # a stand-in for the fused weights: only its identity matters


class TaskStub:
    """A multitask model whose every output depends on the task id t (a (N, 1) tensor; None is refused):
    reward t + 1 at every step, Q value 10 (t + 1) (only reduce="min" or "avg" exist), two Q members (t + 1) and
    2 (t + 1), policy action 0, termination logit ``term_logit[t]``. ``next_and_reward`` insists on the fused
    weights of ``paired_weights``."""

    def __init__(self, episodic: bool = False, term_logit: tuple[float, ...] = (0.0, 0.0, 0.0)) -> None:
        self.episodic = episodic
        self.term_logit = torch.tensor(term_logit)
        self.bins = torch.tensor([-B, B])
        self.action_masks = torch.ones(3, 1)

    @staticmethod
    def _t(z: torch.Tensor, task: torch.Tensor | None) -> torch.Tensor:
        assert task is not None, "the task ids were not passed on"
        return (task.view(-1, *([1] * (z.dim() - 1))).float() + 1).expand(*z.shape[:-1], 1)  # (N, S, 1)

    def paired_weights(self):
        return PAIRED

    def next_and_reward(self, z, a, task=None, paired=None):
        assert paired is PAIRED, "the fused weights were not passed on"
        return z, self._t(z, task)

    def next(self, z, a, task=None):
        return z

    def termination_logits(self, z, task=None):
        self._t(z, task)
        return self.term_logit[task.view(-1)].view(-1, *([1] * (z.dim() - 1))).expand(*z.shape[:-1], 1)

    def pi(self, z, task=None):
        self._t(z, task)
        a = torch.zeros(*z.shape[:-1], 1)
        return a, {"mean": a}

    def q_value(self, z, a, task=None, reduce="min", target=False, detach=False):
        assert reduce in ("min", "avg"), reduce
        t = self._t(z, task)
        return 10 * t if reduce == "avg" else 5 * t  # avg != min: the stub tells them apart

    def q_logits(self, z, a, task=None, target=False, detach=False, members=None):
        t = self._t(z, task)
        return encode(torch.stack([t, 2 * t]))


def planner(**kw) -> MPPI:
    return MPPI(parse_overrides([f"{k}={v}" for k, v in {"horizon": 3, **kw}.items()]), 1)


TASK = torch.tensor([0, 2]).view(2, 1)
G = 0.9


def estimate(model, coef=0.0):
    z, actions = torch.zeros(2, 4, 3), torch.zeros(3, 2, 4, 1)
    return MPPI.estimate_value(planner(), model, z, actions, TASK, G, model.paired_weights(), coef)


@pytest.mark.parametrize("coef", [0.0, 0.5])
def test_value_estimate_passes_task_fused_weights_and_avg_reduction_to_the_model(coef):
    """Row t: (t + 1)(1 + g + g^2) + g^3 * 10 (t + 1), minus the undiscounted penalty u at the 3 steps and the
    terminal state, u = c |mean(q)| std(q) = c * 1.5 (t + 1) * (t + 1) / sqrt(2) for members (t + 1), 2 (t + 1)."""
    value = estimate(TaskStub(), coef)
    assert value.shape == (2, 4, 1)
    for row, t in enumerate((1.0, 3.0)):
        u = coef * 1.5 * t * t / math.sqrt(2)
        expected = t * (1 + G + G**2) + G**3 * 10 * t - 4 * u
        # float32 sums of a few terms of size ~30; the stub's two-bin decoding is exact to ~1e-6 relative
        torch.testing.assert_close(value[row], torch.full((4, 1), expected), rtol=1e-5, atol=1e-5)


def test_episodic_value_estimate_stops_at_each_tasks_predicted_termination():
    """Task 2 predicts termination (logit 5) after the first step: its value is that step's reward, 3. Task 0's
    logit is exactly 0, a termination probability of exactly 0.5, which is not > 0.5: it runs on."""
    value = estimate(TaskStub(episodic=True, term_logit=(0.0, 0.0, 5.0)))
    torch.testing.assert_close(value[0], torch.full((4, 1), (1 + G + G**2) + G**3 * 10), rtol=1e-6, atol=0)
    torch.testing.assert_close(value[1], torch.full((4, 1), 3.0), rtol=0, atol=0)


class DeviceStub(TaskStub):
    """Outputs made like the latents (on their device), no task."""

    def next_and_reward(self, z, a, task=None, paired=None):
        return z, torch.ones_like(z[..., :1])

    def pi(self, z, task=None):
        return torch.zeros_like(z[..., :1]), {}

    def q_value(self, z, a, task=None, reduce="min", target=False, detach=False):
        return torch.ones_like(z[..., :1])


def test_value_estimate_is_built_on_the_latents_device():
    """The meta device stands in for an accelerator: an accumulator made on the default device would not mix."""
    z = torch.zeros(2, 4, 3, device="meta")
    value = planner().estimate_value(DeviceStub(), z, torch.zeros(3, 2, 4, 1, device="meta"), None, G)
    assert value.device == torch.device("meta") and value.shape == (2, 4, 1)


def test_uncertainty_penalty_needs_two_q_functions():
    """parse_overrides refuses num_q < 2 already; a Config built directly reaches the planner's own check, which
    only applies with a positive coefficient."""
    base = parse_overrides([])
    message = "uncertainty_coef > 0 needs the spread of at least 2 Q-functions (num_q >= 2)"
    for coef in (0.5, 2.0):
        with pytest.raises(ValueError) as e:
            MPPI(dataclasses.replace(base, num_q=1, uncertainty_coef=coef), 1)
        assert str(e.value) == message
    assert MPPI(dataclasses.replace(base, num_q=1, uncertainty_coef=0.0), 1).uncertainty_coef == 0.0
