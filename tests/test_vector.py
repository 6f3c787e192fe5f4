"""Vectorized collection (num_envs=N): N envs equal N single-env runs with seeds seed+i, one batched planning call
per vector step with per-env warm starts, N updates per vector step (pretraining once), per-env episode boundaries
in an episodic env, pixels, a real DMControl run, async workers, and resume with N=2.

Most checks use a tiny Gymnasium env registered through :func:`tdmpc2.envs.register` whose observation is
(seed, episode, t, x): its episodes end at steps that depend on the env's seed, so the N envs' boundaries differ,
and x (a random start plus the sum of the actions) ties observations to the env's RNG and to the actions taken.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: headless rendering

import csv
from itertools import pairwise
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from tdmpc2 import checkpoint as ckpt_io
from tdmpc2.buffer import ReplayBuffer
from tdmpc2.config import ConfigError, parse_overrides
from tdmpc2.envs import register
from tdmpc2.envs import registry as envs_registry
from tdmpc2.envs.vector import make_vector_env
from tdmpc2.trainer import OnlineTrainer

from .conftest import tiny_overrides

TASK = "staggered-test"
LIMIT = 12  # time limit (agent steps) of the staggered env
# Episode k of the env built with seed s terminates at SCHEDULE[(k + s) % 8]; None: truncated at the time limit.
SCHEDULE = (5, None, 8, 3, None, 4, 10, 6)


def termination_step(seed: int, episode: int) -> int | None:
    return SCHEDULE[(episode + seed) % len(SCHEDULE)]


class StaggeredEnv(gym.Env):
    """Observation (seed, episode, t, x): episode counts this instance's resets, t the steps in the episode, x a
    uniform(-1, 1) start drawn from the env's RNG at reset plus the sum of the actions."""

    def __init__(self, seed: int = 0) -> None:
        self.env_seed = seed
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.episode, self.t, self.x = -1, 0, 0.0

    def _obs(self) -> np.ndarray:
        return np.array([self.env_seed, self.episode, self.t, self.x], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        self.x = float(self.np_random.uniform(-1.0, 1.0))
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        self.x += float(action[0])
        stop = termination_step(self.env_seed, self.episode)
        return self._obs(), -float(np.square(action).sum()), stop is not None and self.t >= stop, False, {}


@pytest.fixture(scope="module", autouse=True)
def _staggered_task():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(envs_registry, "CUSTOM", dict(envs_registry.CUSTOM))
        register(TASK, StaggeredEnv, max_episode_steps=LIMIT)
        yield


def make_trainer(work: Path, *args: str, **tiny) -> OnlineTrainer:
    return OnlineTrainer(parse_overrides([*tiny_overrides(**tiny), *args, f"work_dir={work}"]))


def rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def stored_episodes(buffer: ReplayBuffer) -> list[dict[str, torch.Tensor]]:
    return buffer.episodes()


def check_staggered_episode(ep: dict[str, torch.Tensor], partial: bool = False) -> int:
    """A complete episode of the staggered env: one seed and episode id, t = 0..T, T its termination step (or the
    time limit), terminated only in the last row of terminated episodes. Returns T. ``partial``: an episode ended
    early by a stop (stored as truncated): shorter, never terminated."""
    obs = ep["obs"]
    n = obs.shape[0]
    assert torch.equal(obs[:, :2], obs[:1, :2].expand(n, 2))
    assert torch.equal(obs[:, 2], torch.arange(n, dtype=torch.float32))
    stop = termination_step(int(obs[0, 0]), int(obs[0, 1]))
    full = stop if stop is not None else LIMIT
    assert n - 1 < full if partial else n - 1 == full
    expected = torch.zeros(n)
    expected[-1] = float(stop is not None and not partial)
    assert torch.equal(ep["terminated"], expected)
    assert torch.isnan(ep["action"][0]).all() and torch.isfinite(ep["action"][1:]).all()
    return n - 1


def assert_same_episode(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert set(a) == set(b)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, equal_nan=True)


def no_eval(trainer: OnlineTrainer) -> OnlineTrainer:
    trainer._eval = lambda step: True  # collection tests do not need (slow) evaluation episodes
    return trainer


@pytest.mark.slow
@pytest.mark.parametrize(("task", "num_envs", "per_env_steps", "backend"), [
    (TASK, 3, 40, "sync"),
    (TASK, 2, 40, "async"),
    ("cartpole-balance", 2, 1001, "sync"),
])
def test_vector_collection_equals_single_env_runs(tmp_path, task, num_envs, per_env_steps, backend):
    """Seed phase (random actions): env i of a num_envs=N run stores exactly the episodes (observations, actions,
    rewards, terminated) of a single-env run with seed 1 + i, each as its own episode."""
    common = [f"task={task}", "eval_freq=100000", "eval_episodes=1", "save_agent=false"]
    steps = num_envs * per_env_steps - 1  # vector steps start at 0, N, ..., N * (per_env_steps - 1)
    vec = no_eval(make_trainer(tmp_path / "vec", *common, f"num_envs={num_envs}", f"vector_backend={backend}",
                               f"steps={steps}", f"seed_steps={steps + 10}"))
    result = vec.train()
    assert result.step == steps and result.num_updates == 0
    envs_of = [int(r["env"]) for r in rows(tmp_path / "vec" / "train.csv")]
    episodes = stored_episodes(vec.buffer)
    assert len(envs_of) == len(episodes) == result.episodes == vec.buffer.num_episodes
    lengths = []
    for i in range(num_envs):
        single = no_eval(make_trainer(tmp_path / f"single{i}", *common, f"seed={1 + i}",
                                      f"steps={per_env_steps - 1}", f"seed_steps={per_env_steps + 10}"))
        single.train()
        expected = stored_episodes(single.buffer)
        mine = [ep for ep, e in zip(episodes, envs_of, strict=True) if e == i]
        assert len(mine) == len(expected) >= 2
        for a, b in zip(mine, expected, strict=True):
            assert_same_episode(a, b)
        if task == TASK:
            assert all(int(ep["obs"][0, 0]) == 1 + i for ep in mine)
            lengths.append([check_staggered_episode(ep) for ep in mine])
    if task == TASK:
        assert len({tuple(x) for x in lengths}) == num_envs  # episode boundaries differ across envs
        assert any(ep["terminated"][-1] == 1 for ep in episodes)
        assert any(ep["terminated"][-1] == 0 for ep in episodes)  # truncated ones too


@pytest.mark.slow
def test_one_batched_plan_per_vector_step_with_per_env_warm_starts(tmp_path):
    """After the seed phase every vector step makes one act call for all 3 envs; t0[i] is true exactly at env i's
    episode start (t == 0), and each plan warm-starts from the previous vector step's plan, evaluations between
    them (which plan for one state) included."""
    trainer = make_trainer(tmp_path, f"task={TASK}", "num_envs=3", "steps=119", "seed_steps=30", "eval_freq=60",
                           "eval_episodes=1", "save_agent=false")
    agent = trainer.agent
    acts, plans = [], []
    act, plan = agent.act, agent._plan_fn

    def recording_act(obs, t0, eval_mode=False, task=None):
        acts.append((obs.clone(), torch.as_tensor(t0).clone(), eval_mode))
        return act(obs, t0=t0, eval_mode=eval_mode, task=task)

    def recording_plan(model, z, prev_mean, t0, *args):
        action, mean, std = plan(model, z, prev_mean, t0, *args)
        plans.append((z.shape[0], prev_mean.clone(), mean.clone()))
        return action, mean, std

    agent.act, agent._plan_fn = recording_act, recording_plan
    trainer.train()
    train_acts = [(obs, t0) for obs, t0, eval_mode in acts if not eval_mode]
    assert len(train_acts) == 40 - 11  # vector steps starting at 33, 36, ..., 117 (0..30 are random)
    mixed = 0
    for obs, t0 in train_acts:
        assert obs.shape == (3, 4) and t0.shape == (3,) and t0.dtype == torch.bool
        assert torch.equal(obs[:, 0], torch.tensor([1.0, 2.0, 3.0]))  # env i in row i
        assert torch.equal(t0, obs[:, 2] == 0)
        mixed += bool(t0.any() and not t0.all())
    assert mixed >= 3
    sizes = [n for n, _, _ in plans]
    first = sizes.index(3)
    assert 1 in sizes[first:]  # the evaluation at agent step 60 planned for one state in between
    train_plans = [(prev, mean) for n, prev, mean in plans if n == 3]
    for (_, before), (prev, _) in pairwise(train_plans):
        assert prev.shape == (agent.cfg.horizon, 3, 1) and torch.equal(prev, before)


@pytest.mark.slow
@pytest.mark.parametrize(("num_envs", "expected"), [
    (3, [0] * 10 + [30 + 2] + [3] * 9 + [1]),  # starts 0..27 seed phase; 30: pretraining (30) + 2; 60: step 60 only
    (4, [0] * 7 + [30 + 1] + [4] * 7 + [1]),  # start 28 covers agent steps 28..31: 30 and 31 count
])
def test_updates_per_vector_step(tmp_path, num_envs, expected):
    """UTD 1 per agent step: N updates per vector step after the seed phase, the seed_steps pretraining once when
    the agent steps first reach seed_steps, none for agent steps past ``steps``: ``steps`` updates in all."""
    trainer = no_eval(make_trainer(tmp_path, f"task={TASK}", f"num_envs={num_envs}", "steps=60", "seed_steps=30",
                                   "eval_freq=1000", "eval_episodes=1", "save_agent=false"))
    events: list[str] = []
    step, update = trainer.envs.step, trainer.agent.update
    trainer.envs.step = lambda actions: events.append("step") or step(actions)
    trainer.agent.update = lambda batch: events.append("update") or update(batch)
    result = trainer.train()
    per_vector_step = [0] * events.count("step")
    k = -1
    for e in events:
        k += e == "step"
        per_vector_step[k] += e == "update"
    assert per_vector_step == expected
    assert result.num_updates == sum(expected) == 60


@pytest.mark.slow
def test_dmcontrol_cartpole_two_envs_trains(tmp_path):
    """Real DMControl cartpole with num_envs=2: the first episodes (one per env) end at agent step 1000, the
    delayed pretraining (seed_steps + 1) runs then, 2 updates per vector step follow; weights change."""
    trainer = make_trainer(tmp_path, "task=cartpole-balance", "num_envs=2", "steps=1040", "seed_steps=100",
                           "eval_freq=1040", "eval_episodes=1")
    initial = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    assert result.step == 1040 and result.num_updates == (100 + 1) + 2 * 19 + 1
    final = result.agent.model.state_dict()
    changed = [k for k in initial if not torch.equal(initial[k], final[k])]
    assert {"encoder.0.weight", "dynamics.0.weight", "reward.2.weight", "Qs.layers.2.weight",
            "pi_net.2.weight"} <= set(changed)
    evals = rows(tmp_path / "eval.csv")
    assert [int(r["agent_step"]) for r in evals] == [0, 1040]
    assert [int(r["step"]) for r in evals] == [0, 2080]  # frames: action repeat 2
    train_rows = rows(tmp_path / "train.csv")
    assert [(int(r["env"]), int(r["agent_step"]), int(float(r["episode_length"]))) for r in train_rows] == [
        (0, 1000, 500), (1, 1000, 500)]
    ckpt = ckpt_io.load_file(tmp_path / "models" / "final.pt")["trainer"]
    assert (ckpt["step"], ckpt["num_updates"], ckpt["num_envs"]) == (1040, result.num_updates, 2)
    episodes = stored_episodes(trainer.buffer)
    assert len(episodes) == 2 and not torch.equal(episodes[0]["obs"][0], episodes[1]["obs"][0])  # seeds 1, 2


@pytest.mark.slow
def test_pixel_observations_two_envs(tmp_path):
    """obs=rgb with 2 envs: one (2, 9, 64, 64) uint8 batch per planning call, row i the last frames of env i."""
    trainer = no_eval(make_trainer(tmp_path, "task=cartpole-balance", "obs=rgb", "num_envs=2", "steps=23",
                                   "seed_steps=7", "eval_freq=1000", "eval_episodes=1", "save_agent=false",
                                   num_channels=1))
    stepped, acted = [], []
    step, act = trainer.envs.step, trainer.agent.act
    trainer.envs.step = lambda actions: stepped.append(step(actions)) or stepped[-1]
    trainer.agent.act = lambda obs, t0, **kw: acted.append((len(stepped), obs.clone())) or act(obs, t0, **kw)
    trainer.train()
    assert len(acted) == 8  # vector steps starting at 8, 10, ..., 22
    for k, obs in acted:
        assert obs.shape == (2, 9, 64, 64) and obs.dtype == torch.uint8
        for i in range(2):
            assert torch.equal(obs[i], torch.from_numpy(stepped[k - 1][i][0]))
        assert not torch.equal(obs[0], obs[1])


@pytest.mark.slow
def test_resume_with_two_envs(tmp_path):
    """num_envs=2: a crash after the checkpoint at agent step 30 (partial episodes dropped, counted as
    unstored_steps), resume, a stop requested during the vector step at agent step 70 (it completes with the
    first of its two updates, the second is owed; the episodes in progress end there as truncated), resume
    again: the run ends with exactly ``steps`` updates, every evaluation once, train.csv matching the buffer,
    complete episodes plus the two the stop ended."""
    args = [f"task={TASK}", "num_envs=2", "steps=120", "seed_steps=20", "eval_freq=40", "eval_episodes=1",
            "checkpoint_freq=30", "save_buffer=true"]
    ckpt_path = tmp_path / "models" / "checkpoint.pt"

    def run(*extra: str, fail_at: int | None = None, stop_at: int | None = None):
        trainer = make_trainer(tmp_path, *args, *extra)
        calls, step = [0], trainer.envs.step

        def failing_step(actions):
            calls[0] += 1
            if calls[0] == fail_at:
                raise RuntimeError("stop here")
            if calls[0] == stop_at:
                trainer.stop.request("test")  # what SIGINT/SIGTERM do
            return step(actions)

        trainer.envs.step = failing_step
        return trainer

    first = run(fail_at=26)  # the vector step starting at agent step 50
    with pytest.raises(RuntimeError, match="stop here"):
        first.train()
    saved = ckpt_io.load_file(ckpt_path)["trainer"]
    assert saved["step"] == 30 and saved["num_updates"] == 20 + 9  # pretraining at 20, then 1 per step 21..29
    stored = sum(n - 1 for n in ckpt_io.load_file(ckpt_path)["buffer"]["lens"])
    assert saved["unstored_steps"] > 0 and stored + saved["unstored_steps"] == 30

    second = run("resume=true", stop_at=(70 - 30) // 2 + 1)
    assert second.train().interrupted
    saved = ckpt_io.load_file(ckpt_path)["trainer"]
    assert saved["step"] == 72 and saved["num_updates"] == 20 + 50 and saved["pending_updates"] == 1
    assert saved["unstored_steps"] == 0  # the episodes in progress were stored (ended by the stop)

    third = run("resume=true")
    result = third.train()
    assert result.step == 120 and result.num_updates == 120 and not result.interrupted
    assert [int(r["agent_step"]) for r in rows(tmp_path / "eval.csv")] == [0, 40, 80, 120]
    log = rows(tmp_path / "train.csv")
    assert len(log) == result.episodes == third.buffer.num_episodes
    agent_steps = [int(r["agent_step"]) for r in log]
    assert agent_steps == sorted(agent_steps) and {int(r["env"]) for r in log} == {0, 1}
    episodes = stored_episodes(third.buffer)
    assert len(episodes) == result.episodes
    stopped = [int(r["agent_step"]) == 72 and int(float(r["episode_length"])) > 0 for r in log]
    for ep, row, partial in zip(episodes, log, stopped, strict=True):
        length = int(float(row["episode_length"]))
        done = check_staggered_episode(ep, partial=partial and length < LIMIT
                                       and length != termination_step(int(ep["obs"][0, 0]), int(ep["obs"][0, 1])))
        assert done == length
        assert int(ep["obs"][0, 0]) == 1 + int(row["env"])


def test_vector_backend_is_validated(monkeypatch):
    """Unknown backends are config errors; async with an unpicklable (lambda) factory says what to do."""
    assert parse_overrides(["vector_backend=async"]).vector_backend == "async"
    with pytest.raises(ConfigError, match="sync, async"):
        parse_overrides(["vector_backend=threads"])
    monkeypatch.setattr(envs_registry, "CUSTOM", dict(envs_registry.CUSTOM))
    register("lambda-test", lambda seed=0: StaggeredEnv(seed), max_episode_steps=LIMIT)
    cfg = parse_overrides(["task=lambda-test", "num_envs=2", "vector_backend=async"])
    with pytest.raises(ValueError, match=r"picklable.*vector_backend=sync"):
        make_vector_env(cfg)
