"""Datasets on disk: the memory-mapped episode-store layout (same batches as the in-memory chunks), `tdmpc2 dataset
info` on good and broken data, `tdmpc2 dataset export` of a real online run, and offline training on the export."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from tdmpc2 import datasets as D
from tdmpc2.buffer import ReplayBuffer
from tdmpc2.cli import main
from tdmpc2.config import parse_overrides
from tdmpc2.envs import make_env
from tdmpc2.offline import OfflineTrainer, load_dataset
from tdmpc2.tasks import MT30, task_set_facts

from .conftest import tiny_overrides

HAS_TENSORDICT = importlib.util.find_spec("tensordict") is not None
FACTS = task_set_facts("mt30")
CARTPOLE = MT30.index("cartpole-swingup")  # 10


def _chunk(tasks: list[int], seed: int, steps: int = 501, terminated: bool = False,
           dtype: torch.dtype = torch.float16) -> dict[str, torch.Tensor]:
    """A chunk in the released mt30 format: one row per entry of ``tasks``, values only in each task's own dims
    (the padded ones zero), a zero dummy action and reward at step 0."""
    g = torch.Generator().manual_seed(seed)
    n = len(tasks)
    obs, action = torch.zeros(n, steps, 24), torch.zeros(n, steps, 6)
    for i, t in enumerate(tasks):
        d, a = FACTS["obs_dims"][t], FACTS["action_dims"][t]
        obs[i, :, :d] = torch.randn(steps, d, generator=g)
        action[i, 1:, :a] = torch.rand(steps - 1, a, generator=g) * 2 - 1
    reward = torch.rand(n, steps, generator=g)
    reward[:, 0] = 0
    out = {"obs": obs.to(dtype), "action": action.to(dtype), "reward": reward.to(dtype),
           "task": torch.tensor(tasks).repeat_interleave(steps).view(n, steps)}
    if terminated:
        term = torch.zeros(n, steps)
        term[0, -1] = 1.0
        out["terminated"] = term
    return out


def _save(chunk: dict[str, torch.Tensor], path: Path, tensordict: bool = False) -> None:
    if tensordict:
        from tensordict import TensorDict

        torch.save(TensorDict(chunk, batch_size=chunk["reward"].shape), path)
    else:
        torch.save(chunk, path)


def _poke(path: Path, row: int, value: float | int, dtype: str, per_row: int = 1, col: int = 0) -> None:
    """Overwrite one value of a raw .bin field in place (a plain file write, so the file's mtime changes)."""
    item = np.dtype(dtype).itemsize
    with open(path, "r+b") as f:
        f.seek((row * per_row + col) * item)
        f.write(np.asarray([value], dtype).tobytes())


# -- the memory-mapped layout samples exactly as the in-memory chunks -------------------------------------------
def test_converted_dataset_gives_the_same_batches_as_the_chunks(tmp_path, capsys):
    src, dst = tmp_path / "chunks", tmp_path / "converted"
    src.mkdir()
    _save(_chunk([8, 6, 8], seed=0), src / "chunk_0.pt")
    _save(_chunk([0, 4], seed=1, terminated=True), src / "chunk_1.pt", tensordict=HAS_TENSORDICT)
    assert main(["dataset", "convert", str(src), str(dst), "progress=false"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert D.is_dataset(dst) and not D.is_dataset(src)

    cfg = parse_overrides(tiny_overrides(task="mt30", data_dir=src, batch_size=16, seed=3))
    _, spec = make_env(cfg)
    in_memory = load_dataset(cfg, spec)
    mapped = load_dataset(cfg.replace(data_dir=str(dst)), spec)
    assert mapped.num_stored_episodes == in_memory.num_stored_episodes == 5
    assert len(mapped) == len(in_memory) == 5 * 501
    # stored as in the chunks (float16), not widened; ids and flags compact on disk
    assert mapped._data["obs"].dtype == torch.float16 and mapped._data["task"].dtype == torch.int16
    for _ in range(6):
        a, b = in_memory.sample(), mapped.sample()
        for name in ("obs", "action", "reward", "terminated", "task"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and torch.equal(x, y), name
    assert set(b.task.tolist()) <= {0, 4, 6, 8}
    # the sampled data comes from the files mapped into this process, not from a copy in memory
    maps = Path("/proc/self/maps").read_text()
    assert str(dst / "obs.bin") in maps and str(dst / "action.bin") in maps
    # the one terminated step (row 3 = chunk_1 row 0, last step) survives the conversion
    term = np.fromfile(dst / "terminated.bin", np.uint8)
    assert term.sum() == 1 and term[3 * 501 + 500] == 1


def test_convert_infers_the_set_and_refuses_to_overwrite(tmp_path):
    src = tmp_path / "chunks"
    src.mkdir()
    _save(_chunk([3], seed=0, dtype=torch.float32), src / "chunk_0.pt")
    check = D.convert(src, tmp_path / "out", progress=False)
    assert check.facts.name == "mt30" and check.episodes == 1  # obs 24, action 6, rows of 501: mt30
    with pytest.raises(D.DatasetError, match="exists: choose another folder or give overwrite=true"):
        D.convert(src, tmp_path / "out", progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(D.DatasetError, match="is not a dataset: overwrite=true replaces datasets only"):
        D.convert(src, tmp_path / "other", overwrite=True, progress=False)
    assert (tmp_path / "other" / "notes.txt").is_file()


def test_replay_store_episodes_skip_the_ones_overwritten(tmp_path):
    """A run's buffer store is FIFO: after a wrap, an episode whose first rows were overwritten is not exported."""
    buf = ReplayBuffer(25, horizon=3, batch_size=2, store=tmp_path / "buffer")
    for n in (10, 10, 8):  # the third wraps to row 0 and overwrites rows 0..7 of the first
        action = torch.rand(n, 1)
        action[0] = float("nan")
        buf.add({"obs": torch.randn(n, 5), "action": action, "reward": torch.rand(n), "terminated": torch.zeros(n)})
    buf.flush()
    store = D.EpisodeStore(tmp_path / "buffer")
    assert store.run_episodes().tolist() == [[10, 10], [0, 8]]  # episodes 2 and 3, oldest first


# -- export of a real online run ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def online_run(tmp_path_factory) -> Path:
    """A finished cartpole-swingup run with its replay buffer on disk: 1,000 agent steps = two 500-step episodes
    (an episode enters the buffer when it ends)."""
    from tdmpc2.trainer import OnlineTrainer

    work = tmp_path_factory.mktemp("cartpole-run")
    cfg = parse_overrides(tiny_overrides(task="cartpole-swingup", steps=1000, eval_episodes=0, save_buffer="true",
                                         work_dir=work))
    OnlineTrainer(cfg).train()
    assert (work / "buffer" / "store.json").is_file() and (work / "models" / "final.pt").is_file()
    return work


@pytest.fixture(scope="module")
def exported(online_run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("exports") / "mt30-cartpole"
    assert main(["dataset", "export", "task=mt30", f"runs={online_run}", f"out={out}", "progress=false"]) == 0
    return out


def _run_rows(run: Path, key: str) -> np.ndarray:
    """A field of the run's buffer store read straight from its file (rows of the two episodes: 0..1001)."""
    meta = json.loads((run / "buffer" / "store.json").read_text())
    dtype, shape = meta["fields"][key]
    return np.fromfile(run / "buffer" / f"{key}.bin", dtype).reshape(meta["capacity"], *shape)[:1002]


def test_export_pads_the_runs_episodes_with_the_sets_task_id(online_run, exported):
    ds = D.open_dataset(exported)
    assert ds.meta["task_set"] == "mt30" and ds.meta["sources"][0]["task"] == "cartpole-swingup"
    assert ds.index.tolist() == [[0, 501, CARTPOLE], [501, 501, CARTPOLE]]
    obs = np.fromfile(exported / "obs.bin", np.float32).reshape(-1, 24)
    action = np.fromfile(exported / "action.bin", np.float32).reshape(-1, 6)
    reward = np.fromfile(exported / "reward.bin", np.float32)
    task = np.fromfile(exported / "task.bin", np.int16)
    run_obs, run_action = _run_rows(online_run, "obs"), _run_rows(online_run, "action")
    run_reward = _run_rows(online_run, "reward")
    assert obs.shape == (1002, 24) and np.array_equal(obs[:, :5], run_obs) and not obs[:, 5:].any()
    later = np.ones(1002, bool)
    later[[0, 501]] = False  # step 0 of each row: dummy action and reward, exported as zeros (the buffer has NaN)
    assert np.isnan(run_action[~later]).all() and not action[~later].any() and not reward[~later].any()
    assert np.array_equal(action[later, :1], run_action[later]) and not action[:, 1:].any()
    assert np.array_equal(reward[later], run_reward[later])
    assert (task == CARTPOLE).all()


def test_export_cuts_episodes_into_rows_and_rolls_out_checkpoints(online_run, tmp_path):
    out = tmp_path / "mixed"
    check = D.export("mt30", out, runs=[online_run], checkpoints=[online_run / "models" / "final.pt"], episodes=1,
                     row_length=100, progress=False)
    ds = D.open_dataset(out)
    # each 501-row episode (500 steps) becomes rows of 100 steps sharing their boundary step: 5 x 100 + 6 rows
    per_episode = [100, 100, 100, 100, 100, 6]
    assert ds.lens.tolist() == per_episode * 3 and check.transitions_per_task[CARTPOLE] == 3 * 500
    obs = np.fromfile(out / "obs.bin", np.float32).reshape(-1, 24)
    action = np.fromfile(out / "action.bin", np.float32).reshape(-1, 6)
    run_obs, run_action = _run_rows(online_run, "obs"), _run_rows(online_run, "action")
    assert np.array_equal(obs[100, :5], run_obs[99]) and np.array_equal(action[101, :1], run_action[100])
    assert not action[100].any()  # the shared step's action is a dummy of the second row
    # the rollout (third episode): planned actions of the checkpoint, padded like the run's
    rollout = slice(2 * 501 + 5, None)  # rows of the shared steps counted once per row
    assert not obs[rollout, 5:].any() and not action[rollout, 1:].any() and np.abs(action[rollout, 0]).max() > 0
    assert [s["kind"] for s in ds.meta["sources"]] == ["run", "rollouts"]


def test_diagnose_reads_a_runs_buffer_against_its_model_without_writing(online_run):
    """benchmarks/diagnose.py: per stored episode the true return (from the buffer), the reward model's error and
    Q against its bootstrapped return; the run folder is left as it was."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("diagnose", Path(__file__).parents[1] / "benchmarks" / "diagnose.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    files = sorted(p for p in online_run.rglob("*") if p.is_file())
    before = [(p, p.stat().st_mtime_ns, p.stat().st_size) for p in files]
    rows = diag.diagnose(online_run)
    reward = _run_rows(online_run, "reward")
    assert [(r["episode"], r["steps"]) for r in rows] == [(0, 500), (1, 500)]
    assert [round(r["return"], 3) for r in rows] == [round(float(reward[1:501].sum()), 3),
                                                    round(float(reward[502:1002].sum()), 3)]
    assert all(np.isfinite([r[c] for c in diag.COLUMNS]).all() and r["reward_err"] >= 0 for r in rows)
    text = diag.summary(rows)
    assert "return >= median (1 episodes)" in text and "return < median (1 episodes)" in text
    assert [(p, p.stat().st_mtime_ns, p.stat().st_size) for p in files] == before


def test_diagnose_dropout_measures_mask_noise_without_writing(online_run):
    """benchmarks/diagnose.py --dropout: the masks' spread of Q is finite and positive wherever Q is not constant, it
    vanishes with the rate set to 0 (the same numbers then come from every draw), and the run folder is left as it
    was."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("diagnose", Path(__file__).parents[1] / "benchmarks" / "diagnose.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    files = sorted(p for p in online_run.rglob("*") if p.is_file())
    before = [(p, p.stat().st_mtime_ns, p.stat().st_size) for p in files]
    real_load = diag.load_agent

    def loaded(run, checkpoint, rate=None):
        """The run's agent with non-zero Q output layers (a short run's may still be near their zero init)."""
        agent, cfg = real_load(run, checkpoint)
        torch.manual_seed(0)
        torch.nn.init.normal_(agent.model.Qs.layers[-1].weight, std=0.5)
        agent.model.target_Qs.load_state_dict(agent.model.Qs.state_dict())
        if rate is not None:
            for net in (agent.model.Qs, agent.model.target_Qs):
                net.layers[0].dropout = rate
        return agent, cfg

    diag.load_agent = loaded
    res = diag.dropout_noise(online_run, draws=4, actions=8)
    assert res["states"] == 1002 and all(np.isfinite(v) for v in res.values())
    assert res["target_mask_std"] > 0 and res["planning_mask_std"] > 0 and res["planning_action_spread"] > 0

    def no_dropout(run, checkpoint):
        return loaded(run, checkpoint, rate=0.0)

    diag.load_agent = no_dropout
    off = diag.dropout_noise(online_run, draws=4, actions=8)
    assert off["target_mask_std"] == 0 and off["planning_mask_std"] == 0 and off["target_mask_mean_shift"] == 0
    assert [(p, p.stat().st_mtime_ns, p.stat().st_size) for p in files] == before


def _stopped_run(tmp_path: Path) -> Path:
    """A cartpole-swingup run folder as a stop and resume leave it: its buffer holds a whole episode (500 steps),
    the 120 steps of the one the stop cut short (not terminated), then another whole one."""
    run = tmp_path / "stopped-run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"task": "cartpole-swingup", "obs": "state"}))
    buf = ReplayBuffer(2000, horizon=3, batch_size=2, store=run / "buffer")
    g = torch.Generator().manual_seed(0)
    for n in (501, 121, 501):
        action = torch.rand(n, 1, generator=g) * 2 - 1
        action[0] = float("nan")
        buf.add({"obs": torch.randn(n, 5, generator=g), "action": action, "reward": torch.rand(n, generator=g),
                 "terminated": torch.zeros(n)}, weight=1.0 if n == 501 else 120 / 500)
    buf.flush()
    return run


def test_export_weighs_the_rows_of_an_episode_a_stop_cut_short(tmp_path, capsys):
    """The cut episode's rows are drawn by their share of a whole row, as in the run's own buffer: whole rows 1,
    the 120-step fragment 120/500 (whole rows of 500 steps), and with rows of 100 (99 steps) its short tail."""
    run = _stopped_run(tmp_path)
    out = tmp_path / "whole-rows"
    D.export("mt30", out, runs=[run], progress=False)
    ds = D.open_dataset(out)
    assert ds.lens.tolist() == [501, 121, 501] and ds.weights.tolist() == [1.0, 120 / 500, 1.0]
    assert ds.meta["weighted_rows"] == 1 and ds.meta["sources"][0]["cut_episodes"] == 1
    assert main(["dataset", "info", str(out), "progress=false"]) == 0
    assert "1 row(s) are parts of episodes a stopped run cut short" in capsys.readouterr().out
    cfg = parse_overrides(tiny_overrides(task="mt30", data_dir=out, steps=1, eval_episodes=0, work_dir=tmp_path))
    env, spec = make_env(cfg)
    env.close()
    assert D.load_buffer(cfg, spec)._weights.tolist() == [1.0, 120 / 500, 1.0]

    cut = tmp_path / "rows-of-100"
    D.export("mt30", cut, runs=[run], row_length=100, progress=False)
    ds = D.open_dataset(cut)
    whole = [100, 100, 100, 100, 100, 6]
    assert ds.lens.tolist() == [*whole, 100, 22, *whole]
    assert ds.weights.tolist() == [1.0] * 6 + [1.0, 21 / 99] + [1.0] * 6

    # a broken weights file is refused before training
    np.save(out / D.WEIGHTS_FILE, np.array([1.0, 0.0, 1.0]))
    with pytest.raises(D.DatasetError, match=r"weights.npy.*weight 0\.0; sampling weights are in \(0, 1\]"):
        D.open_dataset(out)
    np.save(out / D.WEIGHTS_FILE, np.ones(2))
    with pytest.raises(D.DatasetError, match=r"shape \(2,\), expected \(3,\)"):
        D.open_dataset(out)


def test_an_export_of_whole_episodes_writes_no_weights(exported):
    assert not (exported / D.WEIGHTS_FILE).exists() and D.open_dataset(exported).weights.tolist() == [1.0, 1.0]
    assert json.loads((exported / D.DATASET_META).read_text())["sources"][0]["cut_episodes"] == 0


def test_info_summarises_a_good_dataset(exported, capsys):
    assert main(["dataset", "info", str(exported), "progress=false"]) == 0
    out = capsys.readouterr().out
    assert "2 rows (episodes), 1,002 steps, 1,000 transitions; steps per row: 2 x 501" in out
    assert re.search(r"^\s+10\s+cartpole-swingup\s+5\s+1\s+2\s+1,000$", out, flags=re.M)
    assert "check: ok" in out and "tasks with data: 1 of 30" in out


def _broken(exported: Path, tmp_path: Path) -> Path:
    bad = tmp_path / "broken"
    shutil.copytree(exported, bad)
    return bad


def test_info_and_training_name_a_nan_by_file_key_row_and_step(exported, tmp_path, capsys):
    bad = _broken(exported, tmp_path)
    _poke(bad / "obs.bin", 501 + 7, float("nan"), "float32", per_row=24, col=2)  # row 1, step 7
    assert main(["dataset", "info", str(bad), "progress=false"]) == 1
    expected = f"{bad}, key 'obs', row 1 step 7: NaN or inf"
    assert expected in capsys.readouterr().out
    # training runs the same check when the data changed since the last one, before any update
    cfg = parse_overrides(tiny_overrides(task="mt30", data_dir=bad, steps=2, eval_episodes=0, work_dir=tmp_path))
    with pytest.raises(D.DatasetError) as e:
        OfflineTrainer(cfg)
    assert expected in str(e.value) and not (tmp_path / "models").exists()


def test_info_warns_of_padding_and_finds_boundary_and_size_errors(exported, tmp_path, capsys):
    bad = _broken(exported, tmp_path)
    _poke(bad / "action.bin", 3, 0.5, "float32", per_row=6, col=2)  # cartpole has 1 action dim
    padding = (f"{bad}, key 'action', row 0 step 3: non-zero value 0.5 in padded dim 2: cartpole-swingup has 1 "
               "action dims")
    # non-zero padding is a warning: the data stays usable (the reference trains on such values as they are)
    assert main(["dataset", "info", str(bad), "progress=false"]) == 0
    out = capsys.readouterr().out
    assert "check: ok" in out and "warning: 1 finding(s) that do not stop training" in out and padding in out
    cfg = parse_overrides(tiny_overrides(task="mt30", data_dir=bad, batch_size=4))
    spec = make_env(cfg)[1]
    assert D.load_buffer(cfg, spec).num_episodes == 2  # from check.json, which keeps the warning to repeat it
    assert padding in capsys.readouterr().err
    _poke(bad / "row_episode.bin", 10, 2, "int64")  # row 10 claims to be in episode 2
    assert main(["dataset", "info", str(bad), "progress=false"]) == 1
    out = capsys.readouterr().out
    assert padding in out and "check: 1 problem(s)" in out
    assert f"{bad}, key 'row_episode', row 0 step 10: the episode id does not match" in out
    with open(bad / "reward.bin", "r+b") as f:
        f.truncate(100)
    assert main(["dataset", "info", str(bad), "progress=false"]) == 2
    err = capsys.readouterr().err
    assert "reward.bin, key 'reward': the file has 100 bytes; store.json says 1,002 rows of 4 bytes" in err
    assert main(["dataset", "info", str(exported), "task=mt80", "progress=false"]) == 2
    assert "made for task set 'mt30' (30 tasks), not mt80" in capsys.readouterr().err


def test_info_checks_chunks_task_ids_and_shapes(tmp_path, capsys):
    chunk = _chunk([8, 6], seed=0)
    chunk["task"][1, 40:] = 7  # row 1 switches task mid-row
    chunk["task"][0] = 31  # row 0: an id beyond mt30's 30 tasks
    _save(chunk, tmp_path / "chunk_0.pt")
    assert main(["dataset", "info", str(tmp_path), "progress=false"]) == 1
    out = capsys.readouterr().out
    f = tmp_path / "chunk_0.pt"
    assert f"{f}, key 'task', row 1 step 40: the task id changes within the row" in out
    assert f"{f}, key 'task', row 0: task id 31 is not in task set mt30 (ids 0..29)" in out
    torch.save({**chunk, "obs": torch.zeros(2, 501, 39)}, f)
    assert main(["dataset", "info", str(f), "task=mt30", "progress=false"]) == 1
    assert "key 'obs': shape (2, 501, 39), expected (2, 501, 24)" in capsys.readouterr().out


def test_released_chunks_with_non_zero_padding_load_with_a_warning(tmp_path, capsys):
    chunk = _chunk([CARTPOLE, 6], seed=0)
    chunk["obs"][0, 9, 7] = 0.25  # cartpole-swingup has 5 obs dims
    _save(chunk, tmp_path / "chunk_0.pt")
    assert main(["dataset", "info", str(tmp_path), "progress=false"]) == 0
    out = capsys.readouterr().out
    f = tmp_path / "chunk_0.pt"
    warned = f"{f}, key 'obs', row 0 step 9: non-zero value 0.25 in padded dim 7: cartpole-swingup has 5 obs dims"
    assert "check: ok" in out and warned in out
    cfg = parse_overrides(tiny_overrides(task="mt30", data_dir=tmp_path, batch_size=4))
    buf = load_dataset(cfg, make_env(cfg)[1])
    assert buf.num_episodes == 2 and warned in capsys.readouterr().err
    # the values are used as they are, as the reference does
    assert float(buf._data["obs"][9, 7]) == 0.25


def test_export_errors_say_what_is_wrong(online_run, tmp_path):
    with pytest.raises(D.DatasetError, match="needs runs=DIR"):
        D.export("mt30", tmp_path / "x")
    with pytest.raises(D.DatasetError, match="not a task set"):
        D.export("cartpole-swingup", tmp_path / "x", runs=[online_run])
    other = tmp_path / "dog"
    shutil.copytree(online_run, other, ignore=shutil.ignore_patterns("models"))
    cfg = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**cfg, "task": "dog-run"}))
    with pytest.raises(D.DatasetError, match=r"task 'dog-run' is not in this set of 30 tasks"):
        D.export("mt30", tmp_path / "x", runs=[other], progress=False)
    shutil.rmtree(other / "buffer")
    with pytest.raises(D.DatasetError, match="has no saved replay buffer"):
        D.export("mt30", tmp_path / "x", runs=[other], progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / ".x.partial").exists()


def test_dataset_help_lists_its_keys(capsys):
    assert main(["dataset", "--help"]) == 0
    out = capsys.readouterr().out
    for key in ("runs=none", "checkpoints=none", "episodes=10", "row_length=auto", "overwrite=false"):
        assert f"  {key} " in out
    assert main(["dataset", "export", "rnus=x"]) == 2
    assert "Did you mean: runs?" in capsys.readouterr().err


# -- offline training on an exported dataset ---------------------------------------------------------------------
def test_offline_updates_on_the_exported_dataset_change_the_weights(exported, tmp_path, capsys):
    cfg = parse_overrides(tiny_overrides(task="mt30", data_dir=exported, steps=4, eval_episodes=0,
                                         work_dir=tmp_path))
    trainer = OfflineTrainer(cfg)
    assert f"memory-mapped from the dataset {exported}" in capsys.readouterr().out
    assert set(trainer.buffer.sample().task.tolist()) == {CARTPOLE}
    before = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    result = trainer.train()
    after = trainer.agent.model.state_dict()
    assert result.num_updates == 4
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert any(k.startswith("encoder") for k in changed) and any(k.startswith("Qs") for k in changed)
    # only the embedding row of the one task in the data is trained
    emb0, emb1 = before["task_emb.weight"], after["task_emb.weight"]
    assert not torch.equal(emb0[CARTPOLE], emb1[CARTPOLE]) and torch.equal(emb0[0], emb1[0])



def test_diagnose_load_agent_numerics(online_run):
    """benchmarks/diagnose.py load_agent, shared with denormals.py: the same trained weights on the float32 eager
    path (the diagnostics) or on the fast path this machine resolves to (timings of a trained model); any other
    numerics is refused."""
    import importlib.util

    from tdmpc2.agent import resolve_fast_path

    spec = importlib.util.spec_from_file_location("diagnose", Path(__file__).parents[1] / "benchmarks" / "diagnose.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    eager, eager_cfg = diag.load_agent(online_run, None)
    fast, fast_cfg = diag.load_agent(online_run, None, numerics="default")
    assert (eager.cfg.compile, eager.cfg.dtype, eager.cfg.fused_kernels) == (False, "float32", False)
    resolved = resolve_fast_path(fast_cfg)
    assert (fast.cfg.compile, fast.cfg.dtype, fast.cfg.fused_kernels) == (
        resolved.compile, resolved.dtype, resolved.fused_kernels) and fast.cfg.compile
    assert eager_cfg.task == fast_cfg.task == "cartpole-swingup"
    a, b = eager.model.state_dict(), fast.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="numerics"):
        diag.load_agent(online_run, None, numerics="bf16")


def test_diagnose_planning_compares_plans_on_branches_that_leave_the_episode_alone(online_run):
    """benchmarks/diagnose.py --planning: at every comparison step the planner's plan and the prior's sequence get
    the model's value and a real return from a copy of the state; the episode itself (its return with planning)
    is the same with and without the comparisons, and the run folder is left as it was."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("diagnose", Path(__file__).parents[1] / "benchmarks" / "diagnose.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    files = sorted(p for p in online_run.rglob("*") if p.is_file())
    before = [(p, p.stat().st_mtime_ns, p.stat().st_size) for p in files]
    res = diag.planning(online_run, seed=7, every=5, handover=8, steps=12)
    assert res["steps"] == 12 and [r["step"] for r in res["rows"]] == [2, 7]
    for r in res["rows"]:
        assert all(np.isfinite([r[c] for c in ("plan_model", "plan_real", "prior_model", "prior_real")]))
        assert 0 <= r["plan_real"] <= 8 and 0 <= r["prior_real"] <= 8  # cartpole rewards are in [0, 2] per step
    alone = diag.planning(online_run, seed=7, every=10**6, handover=8, steps=12)
    assert alone["rows"] == [] and alone["planned_return"] == res["planned_return"]
    assert alone["prior_return"] == res["prior_return"]
    assert "with the policy prior's mean alone" in diag.planning_summary(res)
    assert [(p, p.stat().st_mtime_ns, p.stat().st_size) for p in files] == before
