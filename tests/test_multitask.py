"""Multitask task sets: the mt30/mt80 env, offline training from a dataset in the released format, evaluation."""

from __future__ import annotations

import importlib.util
import re

import numpy as np
import pytest
import torch

from tdmpc2.cli import main
from tdmpc2.config import ConfigError, parse_overrides
from tdmpc2.envs import make_env
from tdmpc2.offline import OfflineTrainer, load_dataset

from .conftest import tiny_overrides

HAS_TENSORDICT = importlib.util.find_spec("tensordict") is not None


def test_task_sets_use_the_papers_multitask_batch_size():
    assert parse_overrides(["task=mt30"]).batch_size == 1024
    assert parse_overrides(["task=mt80", "batch_size=256"]).batch_size == 256
    assert parse_overrides(["task=cartpole-balance"]).batch_size == 256


def test_multitask_env_pads_observations_and_slices_actions():
    env, spec = make_env(parse_overrides(["task=mt30"]))
    assert spec.obs_shape == (24,) and spec.action_dim == 6 and len(spec.tasks) == 30
    obs, info = env.reset(seed=0, options={"task": "cartpole-balance"})
    assert info["task"] == 8 and obs.shape == (24,) and obs.dtype == np.float32
    assert np.all(obs[5:] == 0) and np.any(obs[:5] != 0)  # cartpole: 5 dims, zero padding after
    obs, _, terminated, _, info = env.step(np.ones(6, dtype=np.float32))  # 6 dims in, 1 used
    assert obs.shape == (24,) and info["task"] == 8 and not terminated
    obs, info = env.reset(seed=0, options={"task": 6})  # by id: acrobot-swingup
    assert info["task"] == 6 and np.all(obs[6:] == 0)
    assert sorted(env._envs) == [6, 8]  # sub-envs are built on first use only
    with pytest.raises(ValueError, match="Did you mean: cartpole-balance"):
        env.reset(options={"task": "cartpole-balanc"})
    with pytest.raises(ValueError, match="out of range"):
        env.reset(options={"task": 30})
    env.close()


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("metaworld") is None, reason="needs tdmpc2[metaworld]")
def test_mt80_includes_metaworld_tasks_with_success():
    env, spec = make_env(parse_overrides(["task=mt80"]))
    assert spec.obs_shape == (39,) and spec.has_success and spec.episode_lengths[65] == 100
    obs, info = env.reset(seed=0, options={"task": "mw-reach"})
    assert info["task"] == 65 and obs.shape == (39,)
    _, _, _, _, info = env.step(np.zeros(6, dtype=np.float32))
    assert "success" in info
    env.close()


def _write_dataset(path, tasks=(8, 6), episodes=2, tensordict=HAS_TENSORDICT, obs_dim=24) -> None:
    """A small dataset chunk in the released mt30 format, from random-action episodes of the real envs: rows of 501
    steps, step 0 holding the first observation and a dummy action/reward, obs padded to 24 and actions to 6."""
    env, spec = make_env(parse_overrides(["task=mt30"]))
    n, T = len(tasks) * episodes, 501
    obs = np.zeros((n, T, obs_dim), np.float32)
    act = np.zeros((n, T, spec.action_dim), np.float32)
    rew = np.zeros((n, T), np.float32)
    task = np.zeros((n, T), np.int64)
    rng = np.random.default_rng(0)
    k = 0
    for i in tasks:
        for e in range(episodes):
            o, _ = env.reset(seed=e, options={"task": i})
            obs[k, 0, :24], task[k] = o, i
            for t in range(1, T):
                a = np.zeros(spec.action_dim, np.float32)
                a[: spec.action_dims[i]] = rng.uniform(-1, 1, spec.action_dims[i])
                o, r, _, _, _ = env.step(a)
                obs[k, t, :24], act[k, t], rew[k, t] = o, a, r
            k += 1
    env.close()
    data = {"obs": torch.from_numpy(obs), "action": torch.from_numpy(act), "reward": torch.from_numpy(rew),
            "task": torch.from_numpy(task)}
    if tensordict:
        from tensordict import TensorDict

        data = TensorDict(data, batch_size=(n, T))
    torch.save(data, path)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("mt30")
    _write_dataset(d / "chunk_0.pt")
    return d


def _offline_args(data_dir, work, **extra):
    keys = dict(task="mt30", data_dir=data_dir, work_dir=work, steps=20, eval_freq=10, eval_episodes=1,
                eval_tasks="cartpole-balance")
    return tiny_overrides(**{**keys, **extra})


@pytest.mark.slow
def test_dataset_rows_become_episodes_with_task_ids(dataset):
    cfg = parse_overrides(_offline_args(dataset, "unused"))
    _, spec = make_env(cfg)
    buf = load_dataset(cfg, spec)
    assert buf.num_stored_episodes == 4 and len(buf) == 4 * 501
    batch = buf.sample()
    assert batch.obs.shape == (cfg.horizon + 1, cfg.batch_size, 24) and batch.action.shape[-1] == 6
    assert set(batch.task.tolist()) <= {6, 8}
    # acrobot (task 6) has one action dim: the padded dims of its sampled actions are zero
    acro = batch.task == 6
    assert torch.all(batch.action[:, acro, 1:] == 0)
    assert torch.isfinite(batch.reward).all()  # the dummy step-0 rewards are never sampled


@pytest.mark.slow
def test_offline_training_updates_weights_logs_and_evaluates(dataset, tmp_path, capsys):
    trainer = OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path)))
    before = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    after = trainer.agent.model.state_dict()
    assert result.num_updates == 20 and not result.interrupted
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert any(k.startswith("encoder") for k in changed) and any(k.startswith("pi_net") for k in changed)
    assert any(k.startswith("task_emb") for k in changed)
    rows = (tmp_path / "eval.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,normalized_score,episode_reward+cartpole-balance")
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "10", "20"]  # the final model is evaluated too
    assert (tmp_path / "models" / "10.pt").is_file() and (tmp_path / "models" / "final.pt").is_file()
    assert len((tmp_path / "train.csv").read_text().splitlines()) == 3  # header + a row per 10 updates

    code = main(["evaluate", f"checkpoint={tmp_path / 'models' / 'final.pt'}", "eval_episodes=1",
                 "eval_tasks=cartpole-balance,pendulum-swingup", f"work_dir={tmp_path / 'ev'}"])
    out = capsys.readouterr().out
    assert code == 0 and "cartpole-balance: reward" in out and "pendulum-swingup: reward" in out
    assert "mt30: normalized score" in out and (tmp_path / "ev" / "eval.json").is_file()


@pytest.mark.slow
def test_offline_run_resumes_from_its_checkpoint(dataset, tmp_path):
    OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path, steps=10))).train()
    with open(tmp_path / "train.csv", "a") as f:  # a row written after the checkpoint by a run that was killed
        f.write("15" + ",0" * 12 + "\n")
    trainer = OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path, steps=20, resume="true")))
    assert trainer.step == 10
    result = trainer.train()
    assert result.step == 20
    iters = [line.split(",")[0] for line in (tmp_path / "eval.csv").read_text().splitlines()[1:]]
    assert iters == ["0", "10", "20"]  # no evaluation repeated after the resume; the final one at 20
    train_iters = [line.split(",")[0] for line in (tmp_path / "train.csv").read_text().splitlines()[1:]]
    assert train_iters == ["10", "20"]


def test_dataset_errors_say_what_is_wrong(tmp_path):
    with pytest.raises(ConfigError, match="data_dir=PATH"):
        OfflineTrainer(parse_overrides(tiny_overrides(task="mt30")))
    with pytest.raises(ConfigError, match=r"no \*.pt dataset chunks.*wget"):
        OfflineTrainer(parse_overrides(tiny_overrides(task="mt30", data_dir=tmp_path)))
    torch.save({"obs": torch.zeros(2, 501, 39), "action": torch.zeros(2, 501, 6), "reward": torch.zeros(2, 501),
                "task": torch.zeros(2, 501, dtype=torch.long)}, tmp_path / "chunk_0.pt")
    with pytest.raises(ValueError, match=r"does not fit task set mt30: obs \(2, 501, 39\), expected \(2, 501, 24\)"):
        OfflineTrainer(parse_overrides(tiny_overrides(task="mt30", data_dir=tmp_path)))


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["current", "released"])
def test_official_multitask_checkpoint_evaluates(tmp_path, capsys, layout):
    """`evaluate task=mt30 model_size=... checkpoint=<official file>` as with the reference's evaluate.py: a state
    dict in the official key format loads and evaluates. "current": the layout since Oct 2024, with task embedding
    and action masks; "released": the Oct 2023 checkpoints' flat `_Qs.params.N` keys and no action masks (the code
    of that time built them from the task set, outside the state dict)."""
    from tdmpc2.agent import TDMPC2
    from tdmpc2.convert import _FLAT_NAMES

    cfg = parse_overrides(tiny_overrides(task="mt30"))
    _, spec = make_env(cfg)
    ours = TDMPC2(cfg, spec).model.state_dict()
    renames = {"encoder.": "_encoder.state.", "dynamics.": "_dynamics.", "reward.": "_reward.", "pi_net.": "_pi.",
               "task_emb.": "_task_emb.", "target_Qs.layers.": "_target_Qs_params.", "Qs.layers.": "_Qs.params."}
    official = {}
    for k, v in ours.items():
        if k == "action_masks":
            if layout == "current":
                official["_action_masks"] = v
            continue
        q = re.fullmatch(r"(target_)?Qs\.layers\.(\d+)\.(.+)", k)
        if layout == "released" and q:
            n = 4 * int(q[2]) + _FLAT_NAMES.index(q[3])
            official[f"_{q[1] or ''}Qs.params.{n}"] = v
            continue
        prefix = next(p for p in renames if k.startswith(p))
        official[renames[prefix] + k[len(prefix):]] = v
    torch.save({"model": official}, tmp_path / "mt30-tiny.pt")
    code = main(["evaluate", *tiny_overrides(task="mt30"), f"checkpoint={tmp_path / 'mt30-tiny.pt'}",
                 "eval_episodes=1", "eval_tasks=8", f"work_dir={tmp_path}"])
    out = capsys.readouterr().out
    assert code == 0 and "cartpole-balance: reward" in out and "normalized score" in out


@pytest.fixture(scope="module")
def pretrained(dataset, tmp_path_factory):
    """A tiny mt30 model trained offline for a few updates."""
    work = tmp_path_factory.mktemp("mt30-run")
    OfflineTrainer(parse_overrides(_offline_args(dataset, work, steps=5, eval_episodes=0))).train()
    return work / "models" / "final.pt"


@pytest.mark.slow
def test_finetuning_starts_from_the_multitask_model_and_trains(pretrained, tmp_path, capsys):
    from tdmpc2.checkpoint import load_file
    from tdmpc2.trainer import OnlineTrainer

    args = tiny_overrides(task="cartpole-swingup", finetune=pretrained, finetune_task="cartpole-balance",
                          steps=600, seed_steps=500, eval_freq=500, eval_episodes=1, work_dir=tmp_path)
    trainer = OnlineTrainer(parse_overrides(args))
    assert trainer.cfg.finetune_set == "mt30" and trainer.spec.obs_shape == (24,) and trainer.spec.action_dim == 6
    src = load_file(pretrained)["agent"]["model"]
    start = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    assert torch.equal(start["task_emb.weight"][0], src["task_emb.weight"][8])  # cartpole-balance's embedding
    assert torch.equal(start["action_masks"], torch.tensor([[1.0, 0, 0, 0, 0, 0]]))
    assert all(torch.equal(start[k], v) for k, v in src.items() if k not in ("task_emb.weight", "action_masks"))
    result = trainer.train()
    end = trainer.agent.model.state_dict()
    assert result.num_updates > 0
    # Every stored action, the seed phase's random ones (steps 0..500) included, is zero in the padded dimensions
    # (cartpole has 1 of the set's 6), as the multitask data, the planner and the policy have them.
    actions = torch.cat([ep["action"][1:] for ep in trainer.buffer.episodes()])
    assert len(actions) >= 500 and actions[:, 0].abs().sum() > 0 and torch.equal(actions[:, 1:],
                                                                                  torch.zeros_like(actions[:, 1:]))
    assert not torch.equal(start["encoder.0.weight"], end["encoder.0.weight"])
    assert not torch.equal(start["task_emb.weight"], end["task_emb.weight"])
    assert main(["evaluate", f"checkpoint={tmp_path / 'models' / 'final.pt'}", "eval_episodes=1"]) == 0
    assert "cartpole-swingup: reward" in capsys.readouterr().out


@pytest.mark.slow
def test_finetuning_errors_are_clear(pretrained, tmp_path, capsys):
    base = tiny_overrides(finetune=pretrained)
    assert main(["train", *base, "task=dog-run"]) == 2
    assert "does not fit a model trained on mt30" in capsys.readouterr().err
    assert main(["train", *base, "task=cartpole-swingup", "finetune_task=cartpole-balanse"]) == 2
    assert "Did you mean: cartpole-balance" in capsys.readouterr().err
    assert main(["train", *tiny_overrides(task="cartpole-swingup", finetune=pretrained, mlp_dim=64)]) == 2
    assert "does not match this model" in capsys.readouterr().err


@pytest.mark.slow
def test_side_by_side_evaluation_equals_one_task_at_a_time(pretrained):
    """The batched multitask evaluation (one planning call for all tasks per step) gives each task what evaluating
    it alone gives: with the deterministic policy mean (mpc=false) the same episodes, up to float rounding."""
    from tdmpc2.agent import TDMPC2
    from tdmpc2.checkpoint import load_file
    from tdmpc2.evaluation import evaluate_tasks

    cfg = parse_overrides(tiny_overrides(task="mt30", mpc="false"))
    env, spec = make_env(cfg)
    agent = TDMPC2(cfg, spec)
    agent.model.load_state_dict(load_file(pretrained)["agent"]["model"])
    ids = [8, 6, 7]  # cartpole-balance, acrobot-swingup, pendulum-swingup: 1-dim actions, different obs sizes
    side = evaluate_tasks(agent, env, 2, tasks=ids, seed=3)
    alone = evaluate_tasks(agent, env, 2, tasks=ids, seed=3, batched=False)
    assert list(side["tasks"]) == ["cartpole-balance", "acrobot-swingup", "pendulum-swingup"]
    for name, r in alone["tasks"].items():
        assert r["episode_length"] == side["tasks"][name]["episode_length"] == 500
        for key in ("episode_reward", "episode_reward_min", "episode_reward_max"):
            assert side["tasks"][name][key] == pytest.approx(r[key], rel=1e-3, abs=1e-2), (name, key)
    assert side["normalized_score"] == pytest.approx(alone["normalized_score"], rel=1e-3, abs=1e-3)
    env.close()


def test_half_precision_chunks_stay_half_and_sample_float32(tmp_path):
    n, T = 3, 501
    # task 4 (reacher-easy) has 6 obs and 2 action dims: the padded ones are zero, as the load checks
    obs, action = torch.zeros(n, T, 24), torch.zeros(n, T, 6)
    obs[..., :6], action[..., :2] = torch.randn(n, T, 6), torch.rand(n, T, 2)
    torch.save({"obs": obs.half(), "action": action.half(),
                "reward": torch.rand(n, T).half(), "task": torch.full((n, T), 4)}, tmp_path / "chunk_0.pt")
    cfg = parse_overrides(tiny_overrides(task="mt30", data_dir=tmp_path))
    _, spec = make_env(cfg)
    buf = load_dataset(cfg, spec)
    assert buf._data["obs"].dtype == torch.float16  # stored as given
    batch = buf.sample()
    assert batch.obs.dtype == batch.action.dtype == batch.reward.dtype == torch.float32
    assert torch.all(batch.task == 4)


@pytest.mark.slow
def test_offline_training_stops_at_a_safe_point_and_resumes(dataset, tmp_path):
    """SIGTERM in the 13th offline update: it completes, the run stops with a checkpoint at update 13 (the
    evaluation at 10 recorded once, its 10.pt kept); the resumed run does the remaining 7 and evaluates 20."""
    import os
    import signal

    from tdmpc2 import checkpoint as ckpt_io

    first = OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path, eval_episodes=0)))
    initial = {k: v.clone() for k, v in first.agent.model.state_dict().items()}
    update, calls = first.agent.update, [0]

    def signalling(batch):
        calls[0] += 1
        if calls[0] == 13:
            os.kill(os.getpid(), signal.SIGTERM)
        return update(batch)

    first.agent.update = signalling
    result = first.train()
    assert result.interrupted and not result.forced and result.num_updates == 13
    ckpt = ckpt_io.load_file(tmp_path / "models" / "checkpoint.pt")
    assert ckpt["trainer"]["step"] == 13 and ckpt["agent"]["optim"]["state"][0]["step"] == 13
    assert not (tmp_path / "models" / "final.pt").exists()
    second = OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path, eval_episodes=0, resume="true")))
    assert second.step == 13
    result = second.train()
    assert not result.interrupted and result.num_updates == 20
    assert not torch.equal(initial["encoder.0.weight"], second.agent.model.state_dict()["encoder.0.weight"])


@pytest.mark.slow
def test_a_stopped_offline_evaluation_continues_after_its_finished_rounds(dataset, tmp_path):
    """Two tasks side by side, 2 episodes each: SIGTERM 5 steps into the second round of the final evaluation
    (at update 10). The round in progress is dropped, the first is kept in the checkpoint with the random states
    after it; the resumed run plays only the round left, and its evaluation equals an uninterrupted run's."""
    import os
    import signal

    from tdmpc2 import checkpoint as ckpt_io

    args = dict(steps=10, eval_episodes=2, eval_tasks="cartpole-balance,pendulum-swingup")
    first = OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path / "part", **args)))
    act, calls = first.agent.act, [0]

    def signalling(*a, **kw):
        calls[0] += 1
        if calls[0] == 2 * 500 + 500 + 5:  # the evaluation at 0 (two rounds of 500 steps), then at 10
            os.kill(os.getpid(), signal.SIGTERM)
        return act(*a, **kw)

    first.agent.act = signalling
    assert first.train().interrupted
    t = ckpt_io.load_file(tmp_path / "part" / "models" / "checkpoint.pt")["trainer"]
    assert t["step"] == 10 and [e["iteration"] for e in t["evals"]] == [0]
    assert t["eval_progress"]["iteration"] == 10
    assert {n: len(v) for n, v in t["eval_progress"]["tasks"].items()} == {"cartpole-balance": 1,
                                                                           "pendulum-swingup": 1}
    second = OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path / "part", resume="true", **args)))
    act, calls[0] = second.agent.act, 0
    second.agent.act = signalling
    assert not second.train().interrupted
    assert calls[0] == 500  # the second round only
    whole = OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path / "whole", **args)))
    whole.train()
    assert (tmp_path / "part" / "eval.csv").read_text().splitlines()[1:][1].split(",")[:-1] == \
        (tmp_path / "whole" / "eval.csv").read_text().splitlines()[1:][1].split(",")[:-1]  # all but elapsed_time


@pytest.mark.slow
def test_each_offline_evaluation_starts_from_new_initial_states(dataset, tmp_path, monkeypatch):
    """As in the reference (whose env RNG runs on), each evaluation of a run sees other initial states; a resumed run
    sees the same ones as an uninterrupted one (the seed comes from the run's seed and the iteration)."""
    import tdmpc2.offline as offline
    from tdmpc2.runs import eval_seed

    seeds: list[int] = []
    real = offline.evaluate_tasks

    def recording(*args, **kwargs):
        seeds.append(kwargs["seed"])
        return real(*args, **kwargs)

    monkeypatch.setattr(offline, "evaluate_tasks", recording)
    OfflineTrainer(parse_overrides(_offline_args(dataset, tmp_path, seed=3))).train()
    assert seeds == [eval_seed(3, i) for i in (0, 10, 20)] and len(set(seeds)) == 3
