"""Episodic semantics end to end: termination versus truncation in stored episodes, slices that never cross
an episode boundary, the episodic=false paths, and the termination-aware value estimate of the planner.

The stored-episode and slice checks use a tiny Gymnasium env registered through :func:`tdmpc2.envs.register`
whose observation is (episode id, t) and which terminates at known steps; the other checks use real
Gymnasium MuJoCo (gym/Hopper-v5) and DMControl (cartpole-balance) tasks.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: headless rendering

import csv
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from tdmpc2.agent import TDMPC2
from tdmpc2.buffer import ReplayBuffer
from tdmpc2.config import parse_overrides
from tdmpc2.envs import EnvSpec, register
from tdmpc2.envs import registry as envs_registry
from tdmpc2.trainer import OnlineTrainer

from .conftest import tiny_overrides

LIMIT = 12  # time limit (agent steps) of the counting env
# Termination step of episode k is SCHEDULE[k % len(SCHEDULE)]; None: runs into the time limit (truncated).
# The 2-step episode has 3 rows, too short for a slice of H + 1 = 4 rows: stored, but never sampled.
SCHEDULE = (5, None, 8, 2, None, 3, 10, 4)


def termination_step(episode_id: int) -> int | None:
    return SCHEDULE[episode_id % len(SCHEDULE)]


class CountingEnv(gym.Env):
    """Observation = (episode id, t): episode id counts resets of this instance, t the steps in the episode.
    Episodes terminate at ``termination_step(id)`` (if not None); the time limit comes from register()."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.episode = -1
        self.t = 0

    def _obs(self) -> np.ndarray:
        return np.array([self.episode, self.t], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        stop = termination_step(self.episode)
        terminated = stop is not None and self.t >= stop
        return self._obs(), -float(np.square(action).sum()), terminated, False, {}


def rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def stored_episodes(buffer: ReplayBuffer) -> list[dict[str, torch.Tensor]]:
    return buffer.episodes()


def check_slices(batch, horizon: int) -> int:
    """Every slice lies inside one episode: constant episode id, consecutive t; terminated only where that
    episode terminates (necessarily the last transition of the slice). Returns the number of terminal slices."""
    obs = batch.obs  # (H+1, B, 2)
    assert obs.shape[0] == horizon + 1
    ep, t = obs[..., 0], obs[..., 1]
    assert torch.equal(ep, ep[:1].expand_as(ep)), "a slice crosses an episode boundary"
    assert torch.equal(t - t[:1], torch.arange(horizon + 1, dtype=t.dtype)[:, None].expand_as(t))
    assert torch.isfinite(batch.action).all() and torch.isfinite(batch.reward).all()  # no row-0 NaNs
    term = batch.terminated[..., 0]  # (H, B)
    expected = torch.zeros_like(term)
    for b in range(obs.shape[1]):
        stop = termination_step(int(ep[0, b]))
        for i in range(horizon):
            expected[i, b] = float(stop is not None and int(t[i + 1, b]) == stop)
    assert torch.equal(term, expected)
    assert torch.count_nonzero(term[:-1]) == 0
    return int(term[-1].sum())


@pytest.fixture(scope="module")
def counting_run(tmp_path_factory):
    """Train on the counting env (episodic left at its default) for 250 agent steps."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(envs_registry, "CUSTOM", dict(envs_registry.CUSTOM))
        register("counting-test", CountingEnv, max_episode_steps=LIMIT)
        work = tmp_path_factory.mktemp("counting")
        cfg = parse_overrides([*tiny_overrides(), "task=counting-test", "steps=250", "seed_steps=60",
                               "eval_freq=250", "eval_episodes=1", f"work_dir={work}"])
        assert cfg.episodic is None
        trainer = OnlineTrainer(cfg)
        initial = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
        result = trainer.train()
    return trainer, result, initial, work


@pytest.mark.slow
def test_terminating_env_trains_episodic_by_default(counting_run):
    """episodic unset + a Gymnasium env: termination head, a trained termination loss, updates that moved it."""
    trainer, result, initial, work = counting_run
    assert trainer.spec.can_terminate and trainer.agent.episodic
    assert trainer.agent.model.termination is not None
    assert result.num_updates > 0
    final = result.agent.model.state_dict()
    head = [k for k in final if k.startswith("termination.")]
    assert head and all(not torch.equal(initial[k], final[k]) for k in head)
    logged = [r for r in rows(work / "train.csv") if r.get("termination_loss")]
    assert logged and all(float(r["termination_loss"]) > 0 for r in logged)
    assert "termination_f1" in logged[-1]


@pytest.mark.slow
def test_stored_episodes_terminated_only_at_terminal_row(counting_run):
    """Variable-length episodes; terminated == 1 exactly at the last row of terminated episodes, 0 in every
    row of truncated ones; the buffer agrees with train.csv and with the env's own (episode id, t)."""
    trainer, result, _, work = counting_run
    episodes = stored_episodes(trainer.buffer)
    log = rows(work / "train.csv")
    assert len(log) == result.episodes == trainer.buffer.num_episodes
    # Capacity is steps + 1 rows, and an episode of T steps takes T + 1: the oldest may have been evicted, so
    # the stored ones are the most recent, in order.
    ids = [int(ep["obs"][0, 0]) for ep in episodes]
    assert ids == list(range(result.episodes - len(episodes), result.episodes)) and len(ids) >= 20
    lengths, kinds = set(), set()
    for k, ep in zip(ids, episodes, strict=True):
        row = log[k]
        n = ep["obs"].shape[0]
        T = n - 1  # agent steps of the episode
        assert torch.equal(ep["obs"][:, 0], torch.full((n,), float(k)))  # episode ids in order, none lost
        assert torch.equal(ep["obs"][:, 1], torch.arange(n, dtype=torch.float32))
        stop = termination_step(k)
        assert T == (stop if stop is not None else LIMIT)
        term = ep["terminated"]
        if stop is not None:
            assert term[-1] == 1 and torch.count_nonzero(term[:-1]) == 0
        else:
            assert torch.count_nonzero(term) == 0  # truncation (time limit) is not termination
        assert int(float(row["episode_length"])) == T
        assert float(row["episode_terminated"]) == float(stop is not None)
        assert torch.isnan(ep["action"][0]).all() and torch.isnan(ep["reward"][0])
        assert torch.isfinite(ep["action"][1:]).all() and torch.isfinite(ep["reward"][1:]).all()
        lengths.add(T)
        kinds.add(stop is None)
    assert len(lengths) >= 5 and kinds == {True, False}


@pytest.mark.slow
def test_sampled_slices_never_cross_episode_boundaries(counting_run):
    """The trainer's buffer, and fresh buffers of both sampling modes (one small enough to wrap and evict),
    only ever sample slices inside one episode; terminal transitions do get sampled."""
    trainer, _, _, _ = counting_run
    H = trainer.cfg.horizon
    terminal = sum(check_slices(trainer.buffer.sample(), H) for _ in range(20))
    episodes = stored_episodes(trainer.buffer)
    for sampling, capacity in (("trajectory", 10_000), ("window", 10_000), ("trajectory", 40), ("window", 40)):
        buf = ReplayBuffer(capacity, H, batch_size=256, sampling=sampling, seed=3)
        for ep in episodes:
            buf.add(ep)
            if buf.can_sample():
                terminal += check_slices(buf.sample(), H)
        assert len(buf) <= capacity
        if capacity < 100:
            assert buf.num_stored_episodes < len(episodes)  # old episodes were evicted
        for _ in range(5):
            terminal += check_slices(buf.sample(), H)
    assert terminal > 0
    # The 2-step (3-row) episodes are stored but never start a slice.
    short_ids = {int(ep["obs"][0, 0]) for ep in episodes if ep["obs"].shape[0] == 3}
    assert short_ids
    full = ReplayBuffer(10_000, H, batch_size=512, sampling="window", seed=0)
    for ep in episodes:
        full.add(ep)
    sampled_ids = set(full.sample().obs[0, :, 0].long().tolist())
    assert not sampled_ids & short_ids


@pytest.mark.slow
def test_hopper_random_actions_terminate_and_are_stored(tmp_path):
    """gym/Hopper-v5 falls under random actions: episodic by default, every stored episode ends with
    terminated == 1 in its last row only, and episode lengths vary."""
    pytest.importorskip("mujoco")
    cfg = parse_overrides([*tiny_overrides(), "task=gym/Hopper-v5", "steps=150", "seed_steps=150",
                           "eval_freq=1000", "eval_episodes=1", f"work_dir={tmp_path}"])
    trainer = OnlineTrainer(cfg)
    assert trainer.agent.episodic and trainer.agent.model.termination is not None
    result = trainer.train()
    episodes = stored_episodes(trainer.buffer)
    assert len(episodes) == result.episodes >= 2
    lengths = [ep["obs"].shape[0] - 1 for ep in episodes]
    assert len(set(lengths)) > 1 and max(lengths) < 1000
    for ep in episodes:
        assert ep["terminated"][-1] == 1 and torch.count_nonzero(ep["terminated"][:-1]) == 0
    log = rows(tmp_path / "train.csv")
    assert [int(float(r["episode_length"])) for r in log] == lengths
    assert all(float(r["episode_terminated"]) == 1.0 for r in log)


@pytest.mark.slow
def test_dmcontrol_with_episodic_false_trains(tmp_path):
    """cartpole-balance with episodic=false: no termination head, zero termination loss, weights updated."""
    cfg = parse_overrides([*tiny_overrides(), "task=cartpole-balance", "episodic=false", "steps=510",
                           "seed_steps=50", "eval_freq=100000", "eval_episodes=1", f"work_dir={tmp_path}"])
    assert cfg.episodic is False
    trainer = OnlineTrainer(cfg)
    assert not trainer.agent.episodic and trainer.agent.model.termination is None
    initial = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    # The first (500-step) episode is stored at step 500: seed_steps updates then, one per step after.
    assert result.num_updates == 50 + 10
    final = result.agent.model.state_dict()
    assert not any(k.startswith("termination.") for k in final)
    assert not torch.equal(initial["dynamics.0.weight"], final["dynamics.0.weight"])
    assert torch.count_nonzero(stored_episodes(trainer.buffer)[0]["terminated"]) == 0
    metrics = result.agent.update(trainer.buffer.sample())
    assert metrics["termination_loss"].item() == 0.0 and "termination_f1" not in metrics
    evals = rows(tmp_path / "eval.csv")
    assert [int(r["agent_step"]) for r in evals] == [0] and int(evals[0]["step"]) == 0


def test_terminating_env_with_episodic_false_is_a_clear_error(tmp_path):
    """gym/Hopper-v5 with episodic=false stops at the first termination with an error naming episodic=true."""
    pytest.importorskip("mujoco")
    cfg = parse_overrides([*tiny_overrides(), "task=gym/Hopper-v5", "episodic=false", "steps=2000",
                           "seed_steps=2000", "eval_freq=100000", "eval_episodes=1", f"work_dir={tmp_path}"])
    trainer = OnlineTrainer(cfg)
    assert not trainer.agent.episodic and trainer.agent.model.termination is None
    with pytest.raises(RuntimeError, match=r"gym/Hopper-v5 terminated .*episodic=false.*episodic=true"):
        trainer.train()


# ------------------------------------------------------------------------------------------------------------
# Planner: termination-aware value estimate on a real (randomised) world model
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture
def episodic_agent():
    """A tiny episodic agent whose weights are randomised (reward and Q heads start at zero otherwise)."""
    spec = EnvSpec(task="toy", domain="custom", obs_shape=(5,), action_dim=2, episode_length=100,
                   can_terminate=True)
    agent = TDMPC2(parse_overrides(tiny_overrides(horizon=3)), spec)
    assert agent.episodic
    torch.manual_seed(1)
    with torch.no_grad():
        for p in agent.model.parameters():
            p.normal_(0.0, 0.5)
    return agent


def rollout_value(model, z, actions, discount, stop: int | None) -> torch.Tensor:
    """Reference computation: rewards up to and including step ``stop`` (all if None), plus the terminal
    discounted Q only when the rollout does not terminate."""
    G, disc = torch.zeros(*z.shape[:-1], 1), 1.0
    for t in range(actions.shape[0]):
        r = model.reward_value(z, actions[t])
        z = model.next(z, actions[t])
        G = G + disc * r
        disc = disc * discount
        if stop is not None and t == stop:
            return G
    a, _ = model.pi(z)
    return G + disc * model.q_value(z, a, reduce="avg")


def inputs(agent, N: int = 2, S: int = 6):
    torch.manual_seed(2)
    z = agent.model.encode(torch.randn(N, 5)).unsqueeze(1).expand(N, S, -1)
    actions = torch.rand(agent.cfg.horizon, N, S, 2) * 2 - 1
    return z, actions


@torch.no_grad()
def test_estimate_value_with_termination_head_predicting_zero_and_one(episodic_agent, monkeypatch):
    """Head predicting 'no termination': the full H-step return plus the terminal Q. Head predicting
    termination: only the first reward (the latent after step 0 is terminal), no later rewards, no Q."""
    agent, model, planner = episodic_agent, episodic_agent.model, episodic_agent.planner
    z, actions = inputs(agent)
    discount = 0.9
    values = {}
    for name, logit in (("never", -50.0), ("always", 50.0)):
        monkeypatch.setattr(model, "termination_logits",
                            lambda z, task=None, v=logit: torch.full((*z.shape[:-1], 1), v))
        torch.manual_seed(7)
        values[name] = planner.estimate_value(model, z, actions, None, discount)
    first_reward = model.reward_value(z, actions[0])
    torch.manual_seed(7)
    full = rollout_value(model, z, actions, discount, stop=None)
    assert values["never"].shape == values["always"].shape == (2, 6, 1)
    torch.testing.assert_close(values["never"], full)
    torch.testing.assert_close(values["always"], first_reward)
    assert not torch.allclose(values["never"], values["always"])


@pytest.mark.parametrize("k", [0, 1, 2])
@torch.no_grad()
def test_estimate_value_termination_is_absorbing(episodic_agent, monkeypatch, k):
    """Termination predicted only after step k (later latents say 'alive' again): the value keeps the rewards
    of steps 0..k and drops everything after; in the same batch, samples never predicted to terminate keep the
    full return."""
    agent, model, planner = episodic_agent, episodic_agent.model, episodic_agent.planner
    z, actions = inputs(agent)
    calls = []

    def logits(z, task=None):
        calls.append(None)
        out = torch.full((*z.shape[:-1], 1), -50.0)
        if len(calls) == k + 1:
            out[:, 0::2] = 50.0  # even samples terminate at the latent after step k, odd ones never
        return out

    monkeypatch.setattr(model, "termination_logits", logits)
    torch.manual_seed(7)
    value = planner.estimate_value(model, z, actions, None, 0.95)
    assert len(calls) == agent.cfg.horizon
    torch.manual_seed(7)
    full = rollout_value(model, z, actions, 0.95, stop=None)
    cut = rollout_value(model, z, actions, 0.95, stop=k)
    torch.testing.assert_close(value[:, 1::2], full[:, 1::2])
    torch.testing.assert_close(value[:, 0::2], cut[:, 0::2])
