"""MPPI tests that fail when a part of the planner breaks (no reliance on lucky noise).

The warm-start tests shrink the sampling std to 1e-6: every sample then equals the initial mean to within a few
1e-6 (|N(0, 1)| < 7 for every one of a few hundred draws), so the mean after one iteration is the warm start
itself, whatever the rewards; the tolerances below (1e-4) leave room for that and for float32 rounding.
"""

import math

import torch

from tdmpc2.config import parse_overrides
from tdmpc2.planner import MPPI

from .test_planner import QuadraticModel


def make_planner(A=1, **kw):
    return MPPI(parse_overrides([f"{k}={v}" for k, v in kw.items()]), A)


class MaskedQuadraticModel(QuadraticModel):
    """QuadraticModel with per-task action masks (a multitask model's padded action dimensions)."""

    def __init__(self, target: torch.Tensor, masks: torch.Tensor) -> None:
        super().__init__(target)
        self.action_masks = masks


class ConstantModel(QuadraticModel):
    """Reward 1 at every step and terminal value ``q``: the H-step value is sum_t gamma^t + gamma^H q."""

    def __init__(self, action_dim: int, q: float) -> None:
        super().__init__(torch.zeros(action_dim))
        self.q = q

    def reward_value(self, z, a, task=None):
        return torch.ones(*a.shape[:-1], 1)

    def q_value(self, z, a, task=None, reduce="avg", target=False, detach=False):
        return torch.full((*z.shape[:-1], 1), self.q)


def test_warm_start_is_the_previous_mean_shifted_by_one_step_per_row():
    """Rows with t0=False start from prev_mean[1:] followed by 0; rows with t0=True (mixed in the same batch)
    start from 0. With a near-zero std the mean after one iteration is that start, and so is the executed
    (eval) action: its first step."""
    torch.manual_seed(0)
    planner = make_planner(A=1, iterations=1, num_samples=16, num_elites=4, num_pi_trajs=0,
                           min_std="0.0000001", max_std="0.000001")
    model = QuadraticModel(torch.tensor([0.9]))  # the optimum is far from every start: the start must win
    prev = torch.tensor([[0.1, 0.2, 0.3], [0.5, -0.6, 0.7], [-0.7, 0.4, -0.2]]).unsqueeze(-1)  # (H=3, N=3, A=1)
    t0 = torch.tensor([True, False, False])
    action, mean, _ = planner.plan(model, torch.zeros(3, 4), prev, t0, 0.99, eval_mode=True)
    expected = torch.tensor([[0.0, -0.6, 0.7], [0.0, 0.4, -0.2], [0.0, 0.0, 0.0]]).unsqueeze(-1)
    torch.testing.assert_close(mean, expected, atol=1e-4, rtol=0)
    torch.testing.assert_close(action, expected[0], atol=1e-4, rtol=0)


def test_planner_reaches_known_optimum_from_a_warm_start_only():
    """A horizon-1 budget too small to find the optimum from 0 (std 0.05 around the start) but enough from a warm
    start at the optimum: the warm row ends at the target, the cold row stays near 0. Deterministic: the
    samples lie within 6 std (0.3) of their start."""
    torch.manual_seed(0)
    planner = make_planner(A=1, horizon=2, iterations=1, num_samples=64, num_elites=8, num_pi_trajs=0,
                           min_std=0.01, max_std=0.05)
    target = torch.tensor([0.8])
    model = QuadraticModel(target)
    prev = torch.full((2, 2, 1), 0.8)
    _, mean, _ = planner.plan(model, torch.zeros(2, 4), prev, torch.tensor([False, True]), 0.99, eval_mode=True)
    assert (mean[0, 0] - 0.8).abs().item() < 0.06
    assert mean[0, 1].abs().item() < 0.3


def test_task_masks_zero_padded_action_dims_in_planning():
    """Row 0 is a task with one of its two action dims in use: its actions and means are exactly 0 in the padded
    dim, in eval and in training mode (where the executed action gets noise), although the reward pulls it to
    -0.7. Row 1 (both dims) plans both."""
    torch.manual_seed(0)
    masks = torch.tensor([[1.0, 1.0], [1.0, 0.0]])
    model = MaskedQuadraticModel(torch.tensor([0.5, -0.7]), masks)
    # One iteration: from the second on, the masked mean and std would zero the padded dim of the samples anyway.
    planner = make_planner(A=2, iterations=1, num_samples=64, num_elites=8, num_pi_trajs=0)
    task = torch.tensor([1, 0])
    prev = torch.full((3, 2, 2), 0.3)  # a warm start that is non-zero in the padded dim too
    t0 = torch.tensor([False, False])
    for eval_mode in (True, False):
        action, mean, _ = planner.plan(model, torch.zeros(2, 4), prev, t0, 0.99, task=task, eval_mode=eval_mode)
        assert torch.all(action[0, 1] == 0) and torch.all(mean[:, 0, 1] == 0), eval_mode
        assert action[1, 1].item() != 0 and mean[0, 1, 1].item() < 0, eval_mode  # pulled from 0.3 towards -0.7
    # the std diagnostic averages the task's own dims only: with the std held at 0.5, 0.5 in both rows (0.25 for
    # row 0 if its padded dim, std 0, were counted)
    fixed = make_planner(A=2, iterations=1, num_samples=64, num_elites=8, num_pi_trajs=0, min_std=0.5, max_std=0.5)
    _, _, stats = fixed.plan(model, torch.zeros(2, 4), prev, t0, 0.99, task=task, eval_mode=True)
    torch.testing.assert_close(stats[:, 0], torch.tensor([0.5, 0.5]))


def test_value_estimate_uses_each_rows_discount():
    """estimate_value with per-row (per-task) discounts (N, 1, 1): sum_{t<H} gamma^t * 1 + gamma^H * q, by hand."""
    planner = make_planner(A=1, horizon=3)
    model = ConstantModel(1, q=10.0)
    gammas = [0.95, 0.995]
    z, actions = torch.zeros(2, 5, 4), torch.zeros(3, 2, 5, 1)
    value = planner.estimate_value(model, z, actions, None, torch.tensor(gammas).view(2, 1, 1))
    for i, g in enumerate(gammas):
        expected = 1 + g + g**2 + g**3 * 10.0
        # float32: a few ulps of ~13 (1e-6 relative)
        assert math.isclose(value[i].flatten()[0].item(), expected, rel_tol=1e-6), i
        assert torch.all(value[i] == value[i].flatten()[0])
