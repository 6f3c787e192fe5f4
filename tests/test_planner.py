"""MPPI on a toy model whose optimum is known; bounds, warm start and masks."""

import torch

from tdmpc2.config import parse_overrides
from tdmpc2.planner import MPPI


class QuadraticModel:
    """Latent = nothing useful; reward -(a - target)^2 summed over dims, no terminal value: the best plan is
    a = target at every step."""

    episodic = False

    def __init__(self, target: torch.Tensor) -> None:
        self.target = target
        self.action_masks = torch.ones(1, target.shape[-1])

    def reward_value(self, z, a, task=None):
        return -((a - self.target) ** 2).sum(-1, keepdim=True)

    def next(self, z, a, task=None):
        return z

    def paired_weights(self):
        return None

    def next_and_reward(self, z, a, task=None, paired=None):
        return self.next(z, a, task), self.reward_value(z, a, task)

    def pi(self, z, task=None):
        a = torch.zeros(*z.shape[:-1], self.target.shape[-1])  # a poor prior: the planner must improve on it
        return a, {"mean": a}

    def q_value(self, z, a, task=None, reduce="avg", target=False, detach=False):
        return torch.zeros(*z.shape[:-1], 1)


def make_planner(A=2, **kw):
    return MPPI(parse_overrides([f"{k}={v}" for k, v in kw.items()]), A)


def test_planner_finds_known_optimum():
    torch.manual_seed(0)
    target = torch.tensor([0.6, -0.3])
    model, planner = QuadraticModel(target), make_planner()
    z = torch.zeros(3, 4)
    action, mean, stats = planner.plan(model, z, torch.zeros(3, 3, 2), torch.ones(3, dtype=torch.bool), 0.99,
                                eval_mode=True)
    assert action.shape == (3, 2) and mean.shape == (3, 3, 2) and stats.shape == (3, 2)
    assert (stats[:, 0] >= planner.min_std).all() and (stats[:, 0] <= planner.max_std).all()
    assert ((stats[:, 1] >= 0) & (stats[:, 1] <= 1 + 1e-6)).all()
    assert torch.allclose(action, target.expand(3, 2), atol=0.08)
    assert torch.allclose(mean, target.expand(3, 3, 2), atol=0.05)


def test_actions_in_bounds_and_training_noise():
    torch.manual_seed(0)
    model, planner = QuadraticModel(torch.tensor([5.0, -5.0])), make_planner()  # optimum outside the box
    z = torch.zeros(64, 4)
    a_eval, _, _ = planner.plan(model, z, torch.zeros(3, 64, 2), torch.ones(64, dtype=torch.bool), 0.99, eval_mode=True)
    a_train, _, _ = planner.plan(model, z, torch.zeros(3, 64, 2), torch.ones(64, dtype=torch.bool), 0.99)
    assert a_eval.abs().max() <= 1 and a_train.abs().max() <= 1
    assert torch.allclose(a_eval, torch.tensor([1.0, -1.0]).expand(64, 2), atol=0.05)


def test_iterations_grow_for_large_action_spaces():
    assert make_planner(A=6).iterations == 6 and make_planner(A=21).iterations == 8



def test_prior_share_is_the_elites_score_held_by_the_prior_trajectories():
    """The toy prior proposes a = 0 everywhere: optimal when the target is 0 (its trajectories are the best
    elites and hold much of the score), useless when the target is far (they never make the elites)."""
    shares = {}
    for target in (0.0, 0.9):
        torch.manual_seed(0)
        planner = make_planner(num_pi_trajs=24)
        _, _, stats = planner.plan(QuadraticModel(torch.full((2,), target)), torch.zeros(4, 4), torch.zeros(3, 4, 2),
                                   torch.ones(4, dtype=torch.bool), 0.99, eval_mode=True)
        shares[target] = stats[:, 1]
    assert (shares[0.0] > 0.2).all() and (shares[0.9] == 0).all(), shares
    torch.manual_seed(0)
    _, _, stats = make_planner(num_pi_trajs=0).plan(QuadraticModel(torch.zeros(2)), torch.zeros(4, 4),
                                                    torch.zeros(3, 4, 2), torch.ones(4, dtype=torch.bool), 0.99)
    assert (stats[:, 1] == 0).all()  # no prior trajectories
