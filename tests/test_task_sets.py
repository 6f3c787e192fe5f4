"""Task sets of your own (``task=set:a,b,...`` / ``task=set:<file>``) on real cheap envs, and the task-embedding plot
(``tdmpc2 embeddings``)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from tdmpc2 import tasks as T
from tdmpc2.cli import main
from tdmpc2.config import ConfigError, parse_overrides
from tdmpc2.envs import MissingExtraError, make_env

from .conftest import tiny_overrides

# Two DMControl tasks (static facts) and a Gymnasium classic-control task, whose facts come from its env:
# obs 3, 1 action, 200-step episodes, and it can terminate.
TASKS = ("cartpole-swingup", "reacher-easy", "gym/Pendulum-v1")
SET = "set:" + ",".join(TASKS)


def _discount(L: int) -> float:
    """The paper's heuristic, written out: (L/5 - 1) / (L/5) clipped to [0.95, 0.995]."""
    return min(max((L / 5 - 1) / (L / 5), 0.95), 0.995)


def test_a_set_is_named_by_a_list_or_a_file_and_recorded_as_its_list(tmp_path):
    listed = parse_overrides(["task=set: cartpole-swingup, reacher-easy ,gym/Pendulum-v1,", "model_size=1"])
    assert listed.task == SET and listed.multitask and listed.batch_size == 1024  # the paper's multitask batch
    assert str(listed.run_dir) == "logs/set-cartpole-swingup+reacher-easy+gym_Pendulum-v1/1/default"
    f = tmp_path / "tasks.txt"
    f.write_text("# my set\ncartpole-swingup   # id 0\n\nreacher-easy\n  gym/Pendulum-v1\n")
    from_file = parse_overrides([f"task=set:{f}", "model_size=1"])
    assert from_file.task == SET  # read once: the run does not depend on the file later
    assert T.set_tasks(f"set:{f}") == T.set_tasks(SET) == TASKS
    assert T.set_tasks("mt30") is T.MT30 and len(T.set_tasks("mt80")) == 80
    # task_dim, the reference rule as written (96 for mt80 or model sizes 1/317, else 64): a set is not mt80
    assert from_file.effective_task_dim == 96
    assert parse_overrides([f"task={SET}", "model_size=5"]).effective_task_dim == 64
    assert parse_overrides(["task=mt80", "model_size=5"]).effective_task_dim == 96
    long = parse_overrides(["task=set:" + ",".join(T.MT30[:12])])
    assert str(long.run_dir).startswith("logs/set-12tasks-") and ":" not in str(long.run_dir)


@pytest.mark.parametrize(("text", "needle"), [
    ("set:cartpole-swingap,reacher-easy", "entry 1: unknown task 'cartpole-swingap'. Did you mean: cartpole-swingup"),
    ("set:cartpole-swingup,reacher-easy,cartpole-swingup", "'cartpole-swingup' is listed twice (first at entry 1)"),
    ("set:mt30,reacher-easy", "'mt30' is a task set; sets cannot be nested"),
    ("set:missing/tasks.txt", "task set file 'missing/tasks.txt' does not exist"),
    ("set:", "lists no tasks"),
])
def test_bad_sets_are_refused_naming_the_entry(text, needle, capsys):
    assert main(["describe", f"task={text}"]) == 2
    assert needle in capsys.readouterr().err


def test_a_bad_line_of_a_set_file_is_named(tmp_path):
    f = tmp_path / "tasks.txt"
    f.write_text("cartpole-swingup\n# comment\nreacher-eazy\n")
    with pytest.raises(ConfigError, match=r"tasks.txt, line 3: unknown task 'reacher-eazy'. Did you mean: reacher-e"):
        parse_overrides([f"task=set:{f}"])


def test_set_env_pads_observations_masks_actions_and_has_per_task_discounts():
    from tdmpc2.agent import TDMPC2

    cfg = parse_overrides(tiny_overrides(task=SET))
    env, spec = make_env(cfg)
    # cartpole obs 5 / 1 action, reacher 6 / 2, Pendulum-v1 3 / 1 (read from its env, which is kept for use)
    assert spec.tasks == TASKS and spec.obs_shape == (6,) and spec.action_dim == 2
    assert spec.action_dims == (1, 2, 1) and spec.episode_lengths == (500, 500, 200)
    assert spec.can_terminate and not spec.has_success  # Pendulum-v1 may terminate (a Gymnasium env)
    assert sorted(env._envs) == [2]
    for i, (obs_dim, action_dim) in enumerate([(5, 1), (6, 2), (3, 1)]):
        obs, info = env.reset(seed=0, options={"task": TASKS[i]})
        assert info["task"] == i and obs.shape == (6,) and np.all(obs[obs_dim:] == 0)
        assert env.spec_of(i).obs_shape == (obs_dim,) and env.spec_of(i).action_dim == action_dim
        obs, _, _, _, info = env.step(np.full(2, 0.5, np.float32))  # 2 in, the task's own taken
        assert obs.shape == (6,) and info["task"] == i
    agent = TDMPC2(cfg, spec)
    assert torch.equal(agent.model.action_masks, torch.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, 0.0]]))
    assert agent.model.task_emb.weight.shape == (3, 96)
    assert agent.discount.tolist() == pytest.approx([_discount(500), _discount(500), _discount(200)])
    assert agent.discount.tolist() == pytest.approx([0.99, 0.99, 0.975])
    # the planner's and the policy's actions of task 0 (1 action) are zero in the padded dimension
    a = agent.act(torch.from_numpy(env.reset(seed=1, options={"task": 0})[0]).unsqueeze(0), t0=True,
                  eval_mode=True, task=torch.tensor([0]))
    assert a.shape == (1, 2) and a[0, 1] == 0
    env.close()


def test_describe_a_set_lists_its_tasks_masks_and_discounts(capsys):
    assert main(["describe", f"task={SET}", "model_size=1"]) == 0
    out = capsys.readouterr().out
    assert f"world model for {SET} (3 tasks, padded obs 6, padded action 2); model_size=1, task_dim=96" in out
    assert "task                    288" in out  # 3 x 96 embedding parameters
    lines = [line.split() for line in out.splitlines() if line.strip()[:2] in ("0:", "1:", "2:")]
    assert [(w[1], w[3], w[5], w[7], w[9]) for w in lines] == [
        ("cartpole-swingup", "5", "1", "500", "0.9900"), ("reacher-easy", "6", "2", "500", "0.9900"),
        ("gym/Pendulum-v1", "3", "1", "200", "0.9750")]


def _write_set_dataset(path, cfg, rows_per_task: int = 2, T_: int = 31) -> None:
    """A small dataset chunk for the set in the released format, from random-action rollouts of the real envs:
    rows of T_ steps (episode segments), step 0 the first observation with a dummy action and reward, obs padded to
    the set's 6 and actions to its 2 (zero beyond a task's own), task ids = positions in the set."""
    env, spec = make_env(cfg)
    n = len(spec.tasks) * rows_per_task
    obs = np.zeros((n, T_, 6), np.float32)
    act = np.zeros((n, T_, 2), np.float32)
    rew = np.zeros((n, T_), np.float32)
    task = np.zeros((n, T_), np.int64)
    rng = np.random.default_rng(0)
    k = 0
    for i in range(len(spec.tasks)):
        for e in range(rows_per_task):
            obs[k, 0], _ = env.reset(seed=e, options={"task": i})
            task[k] = i
            for t in range(1, T_):
                a = np.zeros(2, np.float32)
                a[: spec.action_dims[i]] = rng.uniform(-1, 1, spec.action_dims[i])
                obs[k, t], rew[k, t], _, _, _ = env.step(a)
                act[k, t] = a
            k += 1
    env.close()
    torch.save({"obs": torch.from_numpy(obs), "action": torch.from_numpy(act), "reward": torch.from_numpy(rew),
                "task": torch.from_numpy(task)}, path)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model trained offline for 6 updates on the set, named by a file that is deleted afterwards; returns
    (final checkpoint, weights before training)."""
    from tdmpc2.offline import OfflineTrainer

    root = tmp_path_factory.mktemp("set-run")
    (root / "data").mkdir()
    _write_set_dataset(root / "data" / "chunk_0.pt", parse_overrides(tiny_overrides(task=SET)))
    listing = root / "my-tasks.txt"
    listing.write_text("\n".join(TASKS) + "\n")
    cfg = parse_overrides(tiny_overrides(task=f"set:{listing}", data_dir=root / "data", work_dir=root / "run",
                                         steps=6, eval_freq=100, eval_episodes=0))
    trainer = OfflineTrainer(cfg)
    assert trainer.buffer.num_stored_episodes == 6 and set(trainer.buffer.sample().task.tolist()) <= {0, 1, 2}
    before = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    assert result.num_updates == 6
    listing.unlink()  # the checkpoint records the list: the file is not needed any more
    return root / "run" / "models" / "final.pt", before


def test_offline_updates_on_a_set_dataset_change_the_weights(trained):
    from tdmpc2.checkpoint import load_file

    path, before = trained
    ckpt = load_file(path)
    after = ckpt["agent"]["model"]
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    for part in ("encoder", "dynamics", "reward", "pi_net", "Qs", "task_emb"):
        assert any(k.startswith(part) for k in changed), part
    assert torch.equal(after["action_masks"], before["action_masks"])
    # the checkpoint records the set as its task list (the file it was named by is gone)
    assert ckpt["config"]["task"] == SET and tuple(ckpt["env_spec"]["tasks"]) == TASKS
    assert tuple(ckpt["env_spec"]["episode_lengths"]) == (500, 500, 200)


def test_evaluate_a_set_checkpoint_per_task_with_the_score_where_defined(trained, tmp_path, capsys):
    path, _ = trained
    assert main(["evaluate", f"checkpoint={path}", "eval_episodes=1", f"work_dir={tmp_path}", "mpc=false"]) == 0
    out = capsys.readouterr().out
    for name in TASKS:
        assert f"{name}: reward" in out
    assert f"{SET}: mean over 3 tasks: reward" in out
    assert "normalized score" in out and "over the 2 of 3 tasks where it is defined" in out
    result = json.loads((tmp_path / "eval.json").read_text())
    per_task = result["tasks"]
    assert [per_task[n]["episode_length"] for n in TASKS] == [500, 500, 200]
    assert result["scored_tasks"] == ["cartpole-swingup", "reacher-easy"]  # DMControl only: Pendulum has no scale
    expected = (per_task["cartpole-swingup"]["episode_reward"] + per_task["reacher-easy"]["episode_reward"]) / 20
    assert result["normalized_score"] == pytest.approx(expected)
    assert result["mean"]["episode_reward"] == pytest.approx(np.mean([per_task[n]["episode_reward"] for n in TASKS]))


def test_a_checkpoint_of_another_set_is_refused_naming_what_differs(trained, capsys):
    path, _ = trained
    reordered = "set:reacher-easy,cartpole-swingup,gym/Pendulum-v1"
    assert main(["evaluate", f"checkpoint={path}", f"task={reordered}", "eval_episodes=1"]) == 2
    err = capsys.readouterr().err
    assert "the same tasks in another order" in err and "id 0 is cartpole-swingup in the checkpoint" in err
    other = "set:cartpole-swingup,reacher-easy,pendulum-swingup"
    assert main(["evaluate", f"checkpoint={path}", f"task={other}", "eval_episodes=1"]) == 2
    err = capsys.readouterr().err
    assert "only in the checkpoint: gym/Pendulum-v1" in err and "only in the current set: pendulum-swingup" in err


def test_checkpoint_round_trip_keeps_the_task_list(trained, tmp_path):
    from tdmpc2 import checkpoint as ckpt_io
    from tdmpc2.agent import TDMPC2

    path, _ = trained
    ckpt = ckpt_io.load_file(path)
    cfg = parse_overrides([], base=parse_overrides(tiny_overrides(task=ckpt["config"]["task"])))
    env, spec = make_env(cfg)
    assert spec.tasks == TASKS
    agent = TDMPC2(cfg, spec)
    ckpt_io.check_compatible(ckpt, cfg, agent.model)
    agent.model.load_state_dict(ckpt["agent"]["model"])
    again = ckpt_io.make_checkpoint(agent, {"step": 0})
    ckpt_io.atomic_save(again, tmp_path / "again.pt")
    loaded = ckpt_io.load_file(tmp_path / "again.pt")
    assert loaded["config"]["task"] == SET and tuple(loaded["env_spec"]["tasks"]) == TASKS
    assert all(torch.equal(v, ckpt["agent"]["model"][k]) for k, v in loaded["agent"]["model"].items())
    env.close()


def test_finetuning_a_set_checkpoint_on_one_task(trained, tmp_path, capsys):
    from tdmpc2.checkpoint import load_file
    from tdmpc2.trainer import OnlineTrainer

    path, _ = trained
    # Pendulum-v1 (one of the set's tasks; 200-step episodes keep the seed phase short), its embedding initialised
    # from the set's cartpole-swingup
    args = tiny_overrides(task="gym/Pendulum-v1", finetune=path, finetune_task="cartpole-swingup", steps=205,
                          seed_steps=200, eval_freq=1000, eval_episodes=0, work_dir=tmp_path)
    trainer = OnlineTrainer(parse_overrides(args))
    # the set is read from the checkpoint; the task is presented like a task of it (obs 6, 2 actions)
    assert trainer.cfg.finetune_set == SET and trainer.spec.obs_shape == (6,) and trainer.spec.action_dim == 2
    assert trainer.agent.model.task_dim == 96 and trainer.cfg.episodic  # the set's model has a termination head
    src = load_file(path)["agent"]["model"]
    start = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    assert torch.equal(start["task_emb.weight"][0], src["task_emb.weight"][0])  # cartpole-swingup's embedding
    assert torch.equal(start["action_masks"], torch.tensor([[1.0, 0.0]]))
    assert all(torch.equal(start[k], v) for k, v in src.items() if k not in ("task_emb.weight", "action_masks"))
    result = trainer.train()
    end = trainer.agent.model.state_dict()
    assert result.num_updates > 0
    assert not torch.equal(start["encoder.0.weight"], end["encoder.0.weight"])
    assert not torch.equal(start["task_emb.weight"], end["task_emb.weight"])
    assert main(["evaluate", f"checkpoint={tmp_path / 'models' / 'final.pt'}", "eval_episodes=1", "mpc=false"]) == 0
    assert "gym/Pendulum-v1: reward" in capsys.readouterr().out
    wrong = "set:cartpole-swingup,reacher-easy"
    assert main(["train", *tiny_overrides(task="cartpole-balance", finetune=path, finetune_set=wrong)]) == 2
    err = capsys.readouterr().err
    assert "finetune_set does not match" in err and "only in the checkpoint: gym/Pendulum-v1" in err


# --- task-embedding plot -------------------------------------------------------------------------------------------


def _read_csv(path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_embeddings_plot_of_a_set_checkpoint(trained, tmp_path, capsys):
    path, _ = trained
    assert main(["embeddings", f"checkpoint={path}", f"out={tmp_path}"]) == 0
    assert "plot:" in capsys.readouterr().out
    rows = _read_csv(tmp_path / "final-task-embeddings.csv")
    assert [r["task"] for r in rows] == list(TASKS) and list(rows[0]) == ["task", "domain", "x", "y"]
    assert [r["domain"] for r in rows] == ["dmcontrol", "dmcontrol", "gym"]
    assert all(math.isfinite(float(r["x"])) and math.isfinite(float(r["y"])) for r in rows)
    assert (tmp_path / "final-task-embeddings.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_embeddings_of_an_official_multitask_checkpoint(tmp_path):
    """A random-weight mt30 model saved in the official key format: its 30 rows are mt30's tasks."""
    from tdmpc2.agent import TDMPC2
    from tdmpc2.embeddings import plot_task_embeddings

    cfg = parse_overrides(tiny_overrides(task="mt30"))
    _, spec = make_env(cfg)
    ours = TDMPC2(cfg, spec).model.state_dict()
    renames = {"encoder.": "_encoder.state.", "dynamics.": "_dynamics.", "reward.": "_reward.", "pi_net.": "_pi.",
               "task_emb.": "_task_emb.", "target_Qs.layers.": "_target_Qs_params.", "Qs.layers.": "_Qs.params."}
    official = {"_action_masks": ours["action_masks"]}
    for k, v in ours.items():
        if k != "action_masks":
            prefix = next(p for p in renames if k.startswith(p))
            official[renames[prefix] + k[len(prefix):]] = v
    torch.save({"model": official}, tmp_path / "mt30-official.pt")
    result = plot_task_embeddings(tmp_path / "mt30-official.pt")
    rows = _read_csv(tmp_path / "mt30-official-task-embeddings.csv")
    assert [r["task"] for r in rows] == list(T.MT30) and {r["domain"] for r in rows} == {"dmcontrol"}
    assert result.coords.shape == (30, 2) and np.isfinite(result.coords).all()
    assert result.png.is_file()
    with pytest.raises(ConfigError, match="has 30 task embeddings, but 2 task names"):
        plot_task_embeddings(tmp_path / "mt30-official.pt", task="set:cartpole-swingup,reacher-easy")


def test_tsne_is_fixed_by_its_seed_and_fits_two_tasks():
    from tdmpc2.embeddings import tsne_2d

    emb = np.random.default_rng(0).normal(size=(5, 8))
    assert np.array_equal(tsne_2d(emb, seed=3), tsne_2d(emb, seed=3))  # perplexity 30 clipped to (5 - 1) / 3
    two = tsne_2d(emb[:2])
    assert two.shape == (2, 2) and np.isfinite(two).all()


def test_tsne_keeps_two_groups_of_embeddings_apart():
    """Two groups of 9 tasks around opposite directions (as tasks of two domains): in the plot every task is
    closer to the farthest task of its own group than to the nearest of the other (the clipped perplexity keeps
    a small set's clusters)."""
    from tdmpc2.embeddings import tsne_2d

    rng = np.random.default_rng(1)
    u = rng.normal(size=16)
    emb = np.concatenate([u + 0.3 * rng.normal(size=(9, 16)), -u + 0.3 * rng.normal(size=(9, 16))])
    xy = tsne_2d(emb / np.linalg.norm(emb, axis=1, keepdims=True))
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    group = np.arange(18) < 9
    same, other = group[:, None] == group[None], group[:, None] != group[None]
    assert (np.where(same, d, 0).max(axis=1) < np.where(other, d, np.inf).min(axis=1)).all()


def test_embeddings_refuse_a_single_task_checkpoint(tmp_path, capsys):
    from tdmpc2 import checkpoint as ckpt_io
    from tdmpc2.agent import TDMPC2

    cfg = parse_overrides(tiny_overrides(task="cartpole-swingup"))
    _, spec = make_env(cfg)
    ckpt_io.atomic_save(ckpt_io.make_checkpoint(TDMPC2(cfg, spec), {"step": 0}), tmp_path / "single.pt")
    assert main(["embeddings", f"checkpoint={tmp_path / 'single.pt'}"]) == 2
    assert "is a single-task model: it has no task embeddings to plot" in capsys.readouterr().err
    assert main(["embeddings", "checkpoint=x.pt", "perplexty=5"]) == 2
    assert "Did you mean: perplexity?" in capsys.readouterr().err


def test_embeddings_without_scikit_learn_name_the_extra(monkeypatch):
    import sys

    from tdmpc2.embeddings import tsne_2d

    monkeypatch.setitem(sys.modules, "sklearn", None)  # import sklearn now raises ImportError
    with pytest.raises(MissingExtraError, match=r"scikit-learn.*pip install 'tdmpc2\[plot\]'"):
        tsne_2d(np.zeros((3, 4)))


def test_embeddings_help_lists_its_keys(capsys):
    assert main(["embeddings", "--help"]) == 0
    out = capsys.readouterr().out
    for key in ("checkpoint=none", "out=none", "task=none", "perplexity=30.0", "seed=0"):
        assert f"  {key} " in out
