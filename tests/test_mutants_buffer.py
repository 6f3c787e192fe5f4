"""Replay-buffer behaviour that mutation testing showed untested (see docs/mutants.md): offline datasets adopted
as storage, refusals, wrapping, batch dtypes, the window sampler's weights, and the memory-mapped store with its
resume. Expected values are counted by hand from the episodes written."""

import json

import numpy as np
import pytest
import torch

from tdmpc2.buffer import ReplayBuffer

from .test_buffer import episode


def dataset(n=3, t=6):
    """n episodes of t rows; obs (eid, row), reward = row, terminated at the last row of episode 1."""
    eid = torch.arange(n, dtype=torch.float32).view(n, 1).expand(n, t)
    row = torch.arange(t, dtype=torch.float32).view(1, t).expand(n, t)
    term = torch.zeros(n, t, dtype=torch.uint8)
    term[1, -1] = 1
    return {"obs": torch.stack([eid, row], -1), "action": row.unsqueeze(-1).clone(), "reward": row.clone(),
            "terminated": term, "task": torch.full((n, t), 7, dtype=torch.int16)}


def test_from_episodes_adopts_the_dataset_as_full_storage():
    buf = ReplayBuffer.from_episodes(dataset(), horizon=2, batch_size=64, seed=0)
    assert len(buf) == 18 and buf.num_stored_episodes == 3 and buf.num_episodes == 3
    assert buf.num_rows_added == 18 and buf.capacity == 18
    assert buf._starts.tolist() == [0, 6, 12] and buf._lens.tolist() == [6, 6, 6]
    b = buf.sample()
    assert b.obs.shape == (3, 64, 2) and b.action.shape == (2, 64, 1) and b.reward.shape == (2, 64, 1)
    eid, row = b.obs[..., 0], b.obs[..., 1]
    assert torch.all(eid == eid[0]) and torch.all(row[1:] - row[:-1] == 1)
    assert torch.equal(b.reward[..., 0], row[1:]) and torch.equal(b.action[..., 0], row[1:])
    # int16 task ids become long, uint8 flags float (terminated only at row 5 of episode 1)
    assert b.task.dtype == torch.long and torch.all(b.task == 7) and b.task.shape == (64,)
    assert b.terminated.dtype == torch.float32
    assert torch.equal(b.terminated[..., 0], ((eid[1:] == 1) & (row[1:] == 5)).float())
    assert set(eid[0].tolist()) == {0.0, 1.0, 2.0}


def test_dataset_shape_refusals():
    data = dataset()
    data["reward"] = data["reward"][:, :5]
    with pytest.raises(ValueError) as e:
        ReplayBuffer.from_episodes(data, 2, 4)
    assert str(e.value) == "all dataset tensors need the same (episodes, steps) leading shape"
    with pytest.raises(ValueError) as e:
        ReplayBuffer.from_storage({"obs": torch.zeros(5, 1), "reward": torch.zeros(4)}, np.array([0]), np.array([4]),
                                  2, 4)
    assert str(e.value) == "all dataset tensors need the same number of rows"


def test_from_storage_indexes_the_given_episodes():
    data = {"obs": torch.arange(10.0).view(10, 1), "action": torch.zeros(10, 1), "reward": torch.arange(10.0),
            "terminated": torch.zeros(10)}
    buf = ReplayBuffer.from_storage(data, np.array([6, 0]), np.array([4, 3]), horizon=2, batch_size=200, seed=1,
                                    sampling="window")
    assert len(buf) == 7 and buf.num_episodes == 2 and buf._ids.tolist() == [0, 1] and buf.sampling == "window"
    starts = buf.sample().obs[0, :, 0]
    # windows of 3 rows: rows 6..9 hold 2, rows 0..2 hold 1 (start 0 only)
    assert set(starts.tolist()) == {0.0, 6.0, 7.0}


def test_add_refusals_name_the_sizes():
    buf = ReplayBuffer(5, horizon=1, batch_size=2)
    with pytest.raises(ValueError) as e:
        buf.add(episode(5, 0))  # 6 rows
    assert str(e.value) == "episode of 6 rows does not fit a buffer of 5 rows"
    bad = episode(2, 0)
    bad["reward"] = bad["reward"][:2]
    with pytest.raises(ValueError) as e:
        buf.add(bad)
    assert str(e.value) == "all episode tensors need the same number of rows"
    buf.add(episode(4, 0))  # 5 rows: exactly the capacity
    assert len(buf) == 5


def test_wrap_keeps_episodes_contiguous_and_episodes_lists_the_oldest_first():
    buf = ReplayBuffer(12, horizon=1, batch_size=4)
    for i, t in enumerate((3, 4, 3)):  # rows 0..3, 4..8, then 4 rows do not fit 9..11: wrap to 0..3
        buf.add(episode(t, i))
    assert buf._starts.tolist() == [4, 0] and buf._cursor == 4 and buf.num_rows_added == 13
    eps = buf.episodes()
    assert [int(e["obs"][0, 0]) for e in eps] == [1, 2] and [len(e["obs"]) for e in eps] == [5, 4]
    assert ReplayBuffer(4, 1, 1).episodes() == []
    buf.add(episode(2, 3))  # rows 4..6 (the cursor): evicts episode 1 (rows 4..8)
    assert buf._starts.tolist() == [0, 4] and buf._ids.tolist() == [2, 3]
    buf.add(episode(4, 4))  # rows 7..11 fit exactly: no wrap, nothing evicted
    assert buf._starts.tolist() == [0, 4, 7] and buf._cursor == 12


def test_can_sample_needs_one_episode_of_horizon_plus_one_rows():
    buf = ReplayBuffer(100, horizon=3, batch_size=2)
    assert not buf.can_sample()
    buf.add(episode(2, 0))  # 3 rows
    assert not buf.can_sample()
    with pytest.raises(RuntimeError) as e:
        buf.sample_indices()
    assert str(e.value) == "no stored episode has the 4 rows a slice needs"
    buf.add(episode(3, 1))  # 4 rows: one window
    assert buf.can_sample()
    idx = buf.sample_indices()
    assert idx.shape == (4, 2) and idx.dtype == np.int64 and np.all(idx == np.arange(3, 7)[:, None])


def test_window_sampling_weights_episodes_by_their_number_of_windows():
    """Windows: 1 (4 rows) and 3 (6 rows): with 40,000 draws the share of the short one is 1/4 within 0.01
    (4.6 standard deviations of a binomial share)."""
    buf = ReplayBuffer(100, horizon=3, batch_size=40_000, sampling="window", seed=0)
    buf.add(episode(3, 0))
    buf.add(episode(5, 1))
    share = (buf.sample().obs[0, :, 0] == 0).float().mean().item()
    assert abs(share - 0.25) < 0.01


def test_batches_are_float32_but_pixels_stay_uint8():
    ep = episode(4, 0)
    ep["obs"] = ep["obs"].half()
    ep["action"] = ep["action"].double()
    buf = ReplayBuffer(10, horizon=2, batch_size=3)
    buf.add(ep)
    b = buf.sample()
    assert (b.obs.dtype, b.action.dtype, b.reward.dtype) == (torch.float32,) * 3 and b.task is None
    pix = episode(4, 0)
    pix["obs"] = torch.arange(5, dtype=torch.uint8).view(5, 1, 1, 1).expand(5, 3, 2, 2).clone()
    buf = ReplayBuffer(10, horizon=2, batch_size=3)
    buf.add(pix)
    assert buf.sample().obs.dtype == torch.uint8


def test_state_dict_copies_only_the_used_rows():
    buf = ReplayBuffer(100, horizon=1, batch_size=2)
    assert buf.state_dict()["data"] is None
    buf.add(episode(3, 0))
    buf.add(episode(5, 1))
    state = buf.state_dict()
    assert {k: len(v) for k, v in state["data"].items()} == {"obs": 10, "action": 10, "reward": 10,
                                                             "terminated": 10}
    assert (state["capacity"], state["cursor"], state["num_episodes"], state["num_rows_added"]) == (100, 10, 2, 10)
    assert "store" not in state
    small = ReplayBuffer(20, horizon=1, batch_size=2)
    small.load_state_dict(state)
    assert small.capacity == 100 and len(small) == 10
    assert torch.equal(small.episodes()[1]["obs"], episode(5, 1)["obs"])


def test_store_files_hold_the_rows_and_a_resume_maps_them_again(tmp_path):
    store = tmp_path / "buffer"
    buf = ReplayBuffer(12, horizon=1, batch_size=4, store=store)
    buf.add(episode(3, 0))
    buf.add(episode(4, 1))
    meta = json.loads((store / "store.json").read_text())
    assert meta == {"capacity": 12, "fields": {"obs": ["float32", [2]], "action": ["float32", [1]],
                                               "reward": ["float32", []], "terminated": ["float32", []],
                                               "row_episode": ["int64", []]}}
    state = buf.state_dict()
    assert state["data"] is None
    assert state["store"] == {"obs": ("float32", [2]), "action": ("float32", [1]), "reward": ("float32", []),
                              "terminated": ("float32", [])}
    rows = np.fromfile(store / "row_episode.bin", np.int64)
    assert rows.tolist() == [1] * 4 + [2] * 5 + [0] * 3
    obs = np.fromfile(store / "obs.bin", np.float32).reshape(12, 2)
    assert obs[4:9].tolist() == episode(4, 1)["obs"].tolist()
    # a resume with a larger capacity grows the files; the episodes are found in them
    resumed = ReplayBuffer(20, horizon=1, batch_size=4, store=store)
    resumed.load_state_dict(state)
    assert resumed.capacity == 20 and resumed.dropped_on_load == 0 and len(resumed) == 9
    assert (store / "obs.bin").stat().st_size == 20 * 2 * 4
    assert json.loads((store / "store.json").read_text())["capacity"] == 20
    assert torch.equal(resumed.episodes()[1]["obs"], episode(4, 1)["obs"])
    assert resumed._cursor == 9 and resumed.num_episodes == 2


def test_a_resume_drops_episodes_overwritten_after_the_checkpoint(tmp_path):
    store = tmp_path / "buffer"
    buf = ReplayBuffer(10, horizon=1, batch_size=4, store=store)
    buf.add(episode(3, 0))  # rows 0..3
    buf.add(episode(3, 1))  # rows 4..7
    state = buf.state_dict()
    buf.add(episode(2, 2))  # wraps: rows 0..2 now belong to episode 2
    buf.flush()
    resumed = ReplayBuffer(10, horizon=1, batch_size=4, store=store)
    resumed.load_state_dict(state)
    assert resumed.dropped_on_load == 1 and resumed._ids.tolist() == [1] and resumed._starts.tolist() == [4]


def test_store_refusals(tmp_path):
    store = tmp_path / "buffer"
    buf = ReplayBuffer(10, horizon=1, batch_size=4, store=store)
    buf.add(episode(3, 0))
    state = buf.state_dict()
    with pytest.raises(ValueError) as e:
        ReplayBuffer(10, 1, 4).load_state_dict(state)
    assert str(e.value) == ("the checkpoint's replay buffer is in a store folder (save_buffer=true): resume with "
                            "save_buffer=true to use it")
    (store / "reward.bin").unlink()
    with pytest.raises(FileNotFoundError) as e:
        ReplayBuffer(10, 1, 4, store=store).load_state_dict(state)
    assert str(e.value) == f"the replay buffer store {store} is missing or does not match the checkpoint"
    other = tmp_path / "other"
    ReplayBuffer(10, 1, 4, store=other).add(episode(3, 0) | {"obs": torch.zeros(4, 3)})  # obs of another shape
    with pytest.raises(FileNotFoundError, match="does not match"):
        ReplayBuffer(10, 1, 4, store=other).load_state_dict(state)


def test_an_in_memory_checkpoint_loads_into_a_store(tmp_path):
    """Rows of a checkpoint that holds them are written to the store, and each row is marked with its episode."""
    mem = ReplayBuffer(10, horizon=1, batch_size=4)
    mem.add(episode(3, 0))
    mem.add(episode(2, 1))
    store = tmp_path / "buffer"
    buf = ReplayBuffer(10, horizon=1, batch_size=4, store=store)
    buf.load_state_dict(mem.state_dict())
    buf.flush()
    assert np.fromfile(store / "row_episode.bin", np.int64).tolist() == [1, 1, 1, 1, 2, 2, 2, 0, 0, 0]
    assert torch.equal(buf.episodes()[1]["obs"], episode(2, 1)["obs"])


# -- defaults, seeds and the index of an empty buffer ------------------------------------------------------------


def _four_episodes(buf):
    for i, t in enumerate((3, 6, 9, 4)):
        buf.add(episode(t, i))
    return buf


def test_defaults_are_trajectory_sampling_with_seed_zero():
    """The constructor's defaults draw exactly what sampling="trajectory", seed=0 draws, and a seed makes the
    draws reproducible (two buffers with the same seed, different ones with another seed)."""
    default = _four_episodes(ReplayBuffer(100, horizon=2, batch_size=64))
    assert default.sampling == "trajectory"
    explicit = _four_episodes(ReplayBuffer(100, horizon=2, batch_size=64, sampling="trajectory", seed=0))
    assert np.array_equal(default.sample_indices(), explicit.sample_indices())
    a = _four_episodes(ReplayBuffer(100, horizon=2, batch_size=64, seed=3)).sample_indices()
    b = _four_episodes(ReplayBuffer(100, horizon=2, batch_size=64, seed=3)).sample_indices()
    c = _four_episodes(ReplayBuffer(100, horizon=2, batch_size=64, seed=4)).sample_indices()
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def _rows_buffer(n, t, **kw):
    """n episodes of t rows added one by one into exactly n * t rows: the same index as from_episodes builds."""
    buf = ReplayBuffer(n * t, horizon=2, batch_size=64, **kw)
    for i in range(n):
        buf.add({k: v[i] for k, v in dataset(n, t).items()})
    return buf


@pytest.mark.parametrize("kw", [{}, {"sampling": "window", "seed": 5}, {"seed": 9}])
def test_from_episodes_and_from_storage_pass_sampling_and_seed_on(kw):
    """from_episodes / from_storage draw the same rows as a buffer filled by add with the same sampling and
    seed (the defaults included): both index episodes at rows 0, 6 and 12."""
    ref = _rows_buffer(3, 6, **kw)
    assert ref._starts.tolist() == [0, 6, 12]
    eps = ReplayBuffer.from_episodes(dataset(3, 6), 2, 64, **kw)
    rows = {k: v.reshape(18, *v.shape[2:]) for k, v in dataset(3, 6).items()}
    sto = ReplayBuffer.from_storage(rows, np.array([0, 6, 12]), np.array([6, 6, 6]), 2, 64, **kw)
    want = ref.sample_indices()
    for buf in (eps, sto):
        assert buf.sampling == kw.get("sampling", "trajectory")
        assert np.array_equal(buf.sample_indices(), want)


def test_the_index_of_an_empty_buffer_is_empty_and_int64():
    buf = ReplayBuffer(10, horizon=1, batch_size=2)
    assert buf.dropped_on_load == 0
    buf.flush()  # an in-memory buffer has no files to flush
    state = buf.state_dict()
    assert state["starts"].tolist() == [] and state["lens"].tolist() == [] and state["ids"].tolist() == []
    assert state["ids"].dtype == np.int64 and state["lens"].dtype == np.int64
    buf.add(episode(2, 0))
    buf.add(episode(3, 1))
    state = buf.state_dict()
    assert state["ids"].tolist() == [0, 1] and state["ids"].dtype == np.int64
    assert state["lens"].tolist() == [3, 4] and state["starts"].tolist() == [0, 3]
    other = ReplayBuffer(10, horizon=1, batch_size=2)
    other.load_state_dict(state)
    assert other.dropped_on_load == 0 and len(other) == 7


def test_from_storage_keeps_an_int64_copy_of_the_index():
    """int32 (or list) start/length arrays become int64 copies: the caller's arrays are not aliased."""
    data = {"obs": torch.arange(10.0).view(10, 1), "action": torch.zeros(10, 1), "reward": torch.zeros(10),
            "terminated": torch.zeros(10)}
    starts, lens = np.array([0, 5], dtype=np.int32), np.array([5, 5], dtype=np.int32)
    buf = ReplayBuffer.from_storage(data, starts, lens, horizon=1, batch_size=2)
    starts[0] = 3
    state = buf.state_dict()
    assert state["starts"].tolist() == [0, 5] and state["starts"].dtype == np.int64
    assert state["lens"].dtype == np.int64 and state["ids"].dtype == np.int64


def test_a_storage_without_episodes_checkpoints_no_rows():
    data = {"obs": torch.zeros(4, 1), "action": torch.zeros(4, 1), "reward": torch.zeros(4),
            "terminated": torch.zeros(4)}
    buf = ReplayBuffer.from_storage(data, np.zeros(0, np.int64), np.zeros(0, np.int64), horizon=1, batch_size=2)
    state = buf.state_dict()
    assert {k: len(v) for k, v in state["data"].items()} == {"obs": 0, "action": 0, "reward": 0, "terminated": 0}


# -- the store's files ---------------------------------------------------------------------------------------


def test_a_store_folder_is_created_with_its_parents_and_store_json_is_indented(tmp_path):
    store = tmp_path / "run" / "deep" / "buffer"
    buf = ReplayBuffer(6, horizon=1, batch_size=2, store=store)
    buf.add(episode(1, 0))
    text = (store / "store.json").read_text()
    assert text.startswith('{\n "capacity": 6,\n "fields": {\n  "obs": [\n   "float32",\n   [\n    2\n   ]\n  ],\n')
    assert text.endswith('  "row_episode": [\n   "int64",\n   []\n  ]\n }\n}\n')


def test_a_store_without_store_json_is_refused_by_name(tmp_path):
    store = tmp_path / "buffer"
    buf = ReplayBuffer(10, horizon=1, batch_size=4, store=store)
    buf.add(episode(3, 0))
    state = buf.state_dict()
    (store / "store.json").unlink()
    with pytest.raises(FileNotFoundError) as e:
        ReplayBuffer(10, 1, 4, store=store).load_state_dict(state)
    assert str(e.value) == f"the replay buffer store {store} is missing or does not match the checkpoint"


def test_a_resume_with_a_smaller_capacity_keeps_the_stores(tmp_path):
    store = tmp_path / "buffer"
    buf = ReplayBuffer(12, horizon=1, batch_size=4, store=store)
    buf.add(episode(3, 0))
    state = buf.state_dict()
    resumed = ReplayBuffer(8, horizon=1, batch_size=4, store=store)
    resumed.load_state_dict(state)
    assert resumed.capacity == 12 and len(resumed) == 4
    meta = json.loads((store / "store.json").read_text())
    assert meta == {"capacity": 12, "fields": {"obs": ["float32", [2]], "action": ["float32", [1]],
                                               "reward": ["float32", []], "terminated": ["float32", []],
                                               "row_episode": ["int64", []]}}
    assert (store / "obs.bin").stat().st_size == 12 * 2 * 4


def test_a_pixel_store_resumes_with_its_dtypes_and_grows(tmp_path):
    """uint8 pixels and int16 task ids keep their dtypes through a resume; the 1-byte pixel file grows to the
    larger capacity: 16 rows * 3*2*2 bytes."""
    store = tmp_path / "buffer"
    ep = episode(3, 0)
    ep["obs"] = torch.arange(4, dtype=torch.uint8).view(4, 1, 1, 1).expand(4, 3, 2, 2).clone()
    ep["task"] = torch.full((4,), 2, dtype=torch.int16)
    buf = ReplayBuffer(8, horizon=1, batch_size=4, store=store)
    buf.add(ep)
    state = buf.state_dict()
    assert state["store"]["obs"] == ("uint8", [3, 2, 2]) and state["store"]["task"] == ("int16", [])
    resumed = ReplayBuffer(16, horizon=1, batch_size=4, store=store)
    resumed.load_state_dict(state)
    assert resumed.capacity == 16 and resumed.dropped_on_load == 0
    assert (store / "obs.bin").stat().st_size == 16 * 12 and (store / "task.bin").stat().st_size == 16 * 2
    got = resumed.episodes()[0]
    assert got["obs"].dtype == torch.uint8 and torch.equal(got["obs"], ep["obs"])
    assert got["task"].dtype == torch.int16 and got["task"].tolist() == [2] * 4


def test_a_store_index_that_lost_every_episode_checkpoints_and_resumes_empty(tmp_path):
    store = tmp_path / "buffer"
    buf = ReplayBuffer(8, horizon=1, batch_size=4, store=store)
    buf.add(episode(3, 0))  # rows 0..3
    state = buf.state_dict()
    buf.add(episode(3, 1))  # rows 4..7
    buf.add(episode(1, 2))  # wraps: rows 0..1 now belong to episode 2
    buf.flush()
    first = ReplayBuffer(8, horizon=1, batch_size=4, store=store)
    first.load_state_dict(state)
    assert first.dropped_on_load == 1 and first.num_stored_episodes == 0
    again = ReplayBuffer(8, horizon=1, batch_size=4, store=store)
    again.load_state_dict(first.state_dict())
    assert again.dropped_on_load == 0 and again.num_stored_episodes == 0 and len(again) == 0


def test_store_files_replaced_under_a_running_buffer_are_written_again_at_flush(tmp_path, capsys):
    """A checkout of a committed run folder replaces its store files under the training process (which keeps
    writing to the unlinked ones): the next flush (every checkpoint) writes them again from memory and maps the
    new files, so that the checkpoint's index and the rows on disk agree; later rows land in the new files."""
    store = tmp_path / "buffer"
    buf = ReplayBuffer(12, horizon=1, batch_size=4, store=store)
    buf.add(episode(3, 0))
    stale = {p.name: p.read_bytes() for p in store.iterdir()}
    buf.add(episode(4, 1))
    buf.flush()
    for name, data in stale.items():  # what `git stash` does: new files with the old content
        (store / name).unlink()
        (store / name).write_bytes(data)
    (store / "store.json").unlink()
    buf.flush()
    assert "written again from memory" in capsys.readouterr().err
    rows = np.fromfile(store / "row_episode.bin", np.int64)
    assert rows.tolist() == [1] * 4 + [2] * 5 + [0] * 3
    assert json.loads((store / "store.json").read_text())["capacity"] == 12
    buf.add(episode(2, 2))  # rows 9..11, written through the new maps
    buf.flush()
    assert capsys.readouterr().err == ""  # nothing replaced since
    resumed = ReplayBuffer(12, horizon=1, batch_size=4, store=store)
    resumed.load_state_dict(buf.state_dict())
    assert resumed.dropped_on_load == 0 and len(resumed) == 12
    assert torch.equal(resumed.episodes()[2]["obs"], episode(2, 2)["obs"])
    assert torch.equal(resumed.episodes()[1]["obs"], episode(4, 1)["obs"])


def test_a_store_checkpointed_before_its_first_episode_writes_no_files(tmp_path):
    store = tmp_path / "buffer"
    buf = ReplayBuffer(12, horizon=1, batch_size=4, store=store)
    state = buf.state_dict()  # a stop before the first episode ended
    assert not store.exists() or not any(store.iterdir())
    resumed = ReplayBuffer(12, horizon=1, batch_size=4, store=store)
    resumed.load_state_dict(state)
    resumed.add(episode(3, 0))
    assert len(resumed) == 4
