"""Replay buffer: contiguous slices inside episodes, FIFO capacity, variable lengths, state round trip."""

import numpy as np
import pytest
import torch

from tdmpc2.buffer import ReplayBuffer


def episode(T, eid, A=1, terminated=False):
    obs = torch.stack([torch.tensor([eid, t], dtype=torch.float32) for t in range(T + 1)])
    term = torch.zeros(T + 1)
    if terminated:
        term[-1] = 1
    act = torch.full((T + 1, A), float(eid))
    act[0] = float("nan")
    rew = torch.arange(T + 1, dtype=torch.float32)
    rew[0] = float("nan")
    return {"obs": obs, "action": act, "reward": rew, "terminated": term}


def test_slices_are_contiguous_and_within_one_episode():
    buf = ReplayBuffer(1000, horizon=3, batch_size=64, seed=0)
    for i, T in enumerate([3, 10, 50, 2]):  # the 2-step episode is too short for a 4-row slice
        buf.add(episode(T, i, terminated=i == 1))
    for _ in range(20):
        b = buf.sample()
        assert b.obs.shape == (4, 64, 2) and b.action.shape == (3, 64, 1) and b.reward.shape == (3, 64, 1)
        eid, t = b.obs[..., 0], b.obs[..., 1]
        assert torch.all(eid == eid[0]) and torch.all(t[1:] - t[:-1] == 1)
        assert not torch.isnan(b.action).any() and not torch.isnan(b.reward).any()
        assert torch.all(b.reward[:, :, 0] == t[1:])  # reward row t belongs to the transition into obs t
        assert torch.all(eid != 3)


def test_terminated_kept_per_step():
    buf = ReplayBuffer(100, horizon=3, batch_size=256, seed=0)
    buf.add(episode(3, 0, terminated=True))
    b = buf.sample()
    assert torch.all(b.terminated[:, :, 0] == torch.tensor([0.0, 0.0, 1.0]).view(3, 1))


def test_trajectory_sampling_is_uniform_over_episodes():
    buf = ReplayBuffer(10_000, horizon=3, batch_size=4000, seed=0)
    buf.add(episode(4, 0))  # 1 window
    buf.add(episode(103, 1))  # 100 windows
    frac_short = (buf.sample().obs[0, :, 0] == 0).float().mean().item()
    assert abs(frac_short - 0.5) < 0.05
    buf.sampling = "window"
    frac_short = (buf.sample().obs[0, :, 0] == 0).float().mean().item()
    assert frac_short < 0.03


def test_fifo_eviction_keeps_episodes_whole():
    buf = ReplayBuffer(25, horizon=3, batch_size=32, seed=0)
    for i in range(6):
        buf.add(episode(9, i))  # 10 rows each
    assert buf.num_stored_episodes == 2 and len(buf) == 20
    ids = set(buf.sample().obs[0, :, 0].tolist())
    assert ids <= {4.0, 5.0}


def test_state_dict_round_trip():
    buf = ReplayBuffer(100, horizon=3, batch_size=8, seed=0)
    for i in range(3):
        buf.add(episode(10, i))
    state = buf.state_dict()
    other = ReplayBuffer(100, horizon=3, batch_size=8, seed=123)
    other.load_state_dict(state)
    assert np.array_equal(buf.sample_indices(), other.sample_indices())
    assert torch.equal(buf.sample().obs, other.sample().obs)


def test_a_cut_episode_is_drawn_by_its_weight():
    """Weights below 1 (episodes a stop cut short) scale an episode's chance in trajectory sampling; whole
    episodes keep the reference's uniform draw, with exactly the same random numbers as before."""
    buf = ReplayBuffer(10_000, horizon=3, batch_size=8000, seed=0)
    for i in range(3):
        buf.add(episode(99, i))  # whole: 100 rows
    plain = ReplayBuffer(10_000, horizon=3, batch_size=8000, seed=0)
    for i in range(3):
        plain.add(episode(99, i))
    expect = np.random.default_rng(0)
    ep = expect.integers(0, 3, size=8000)
    start = np.array([0, 100, 200])[ep] + expect.integers(0, 97, size=8000)  # 97 windows of 4 rows
    assert np.array_equal(plain.sample_indices()[0], start)  # all whole: the uniform draw as it always was
    buf.add(episode(20, 3), weight=0.2)  # 20 of 100 steps, then stopped
    first = buf.sample().obs[0, :, 0]
    share = (first == 3).float().mean().item()
    assert abs(share - 0.2 / 3.2) < 0.01  # uniform over episodes would give 0.25
    for i in range(3):
        assert abs((first == i).float().mean().item() - 1 / 3.2) < 0.02
    buf.sampling = "window"  # weights do not change window sampling (already by size)
    share = (buf.sample().obs[0, :, 0] == 3).float().mean().item()
    assert abs(share - 18 / (3 * 97 + 18)) < 0.01
    with np.testing.assert_raises(ValueError):
        buf.add(episode(5, 4), weight=0.0)


def test_cut_weights_survive_state_and_eviction_and_are_inferred_for_old_checkpoints():
    buf = ReplayBuffer(250, horizon=3, batch_size=16, seed=0)
    buf.add(episode(99, 0))
    buf.add(episode(30, 1), weight=0.3)
    buf.add(episode(99, 2))  # rows 131..230
    state = buf.state_dict()
    assert state["weights"].tolist() == [1.0, 0.3, 1.0]
    other = ReplayBuffer(250, horizon=3, batch_size=16, seed=0)
    other.load_state_dict(state)
    assert other.has_weights and other._weights.tolist() == [1.0, 0.3, 1.0]
    other.add(episode(99, 3))  # wraps to rows 0..99: evicts episode 0
    assert other._ids.tolist() == [1, 2, 3] and other._weights.tolist() == [0.3, 1.0, 1.0]
    # a checkpoint of an earlier version: no weights; a short episode that did not end terminated was cut by a stop
    old = {k: v for k, v in state.items() if k != "weights"}
    again = ReplayBuffer(250, horizon=3, batch_size=16, seed=0)
    again.load_state_dict(old)
    assert not again.has_weights and again._weights.tolist() == [1.0, 1.0, 1.0]
    assert again.infer_cut_weights(99) == 1 and again._weights.tolist() == [1.0, 30 / 99, 1.0]  # 99-step episodes
    short_done = ReplayBuffer(250, horizon=3, batch_size=16, seed=0)
    short_done.add(episode(30, 0, terminated=True))  # ended terminated: a whole (episodic) episode
    assert short_done.infer_cut_weights(99) == 0 and short_done._weights.tolist() == [1.0]


# -- pixel observations: stacks of frames stored by their newest frame --------------------------------------------
def pixel_episode(T, seed, k=3):
    """An episode as obs=rgb gives it: obs[t] = the frames of steps t-k+1..t stacked channel-first, oldest first,
    the first frame standing in before the start (repeated at reset)."""
    g = torch.Generator().manual_seed(seed)
    f = torch.randint(0, 256, (T + 1, 3, 6, 6), dtype=torch.uint8, generator=g)
    obs = torch.stack([torch.cat([f[max(0, t - (k - 1 - j))] for j in range(k)]) for t in range(T + 1)])
    act = torch.rand(T + 1, 2, generator=g)
    act[0] = float("nan")
    return {"obs": obs, "action": act, "reward": torch.rand(T + 1, generator=g), "terminated": torch.zeros(T + 1)}


def _batches_equal(first, *others, n=5):
    """The buffers draw the same batches, sampled in lockstep."""
    for _ in range(n):
        x = first.sample()
        for y in (o.sample() for o in others):
            assert torch.equal(x.obs, y.obs) and torch.equal(x.action, y.action) and torch.equal(x.reward, y.reward)


def test_frame_stacks_are_stored_by_their_newest_frame_with_the_same_batches(tmp_path):
    """A third of the storage, the same batches as storing the whole stacks (slices at episode starts, where
    the first frame is repeated, included: short episodes and FIFO wraps), the same episodes back."""
    whole = ReplayBuffer(70, horizon=3, batch_size=64, seed=5)
    newest = ReplayBuffer(70, horizon=3, batch_size=64, seed=5, frames=3)
    stored = ReplayBuffer(70, horizon=3, batch_size=64, seed=5, frames=3, store=tmp_path / "buffer")
    for i, T in enumerate((20, 4, 30, 12, 25)):  # the last ones wrap and evict the first
        for buf in (whole, newest, stored):
            buf.add(pixel_episode(T, i))
    assert whole._data["obs"].shape[1:] == (9, 6, 6) and newest._data["obs"].shape[1:] == (3, 6, 6)
    assert stored.frames == 3 and stored._data["obs"].shape[1:] == (3, 6, 6)
    _batches_equal(whole, newest, stored)
    for a, b in zip(whole.episodes(), newest.episodes(), strict=True):
        assert torch.equal(a["obs"], b["obs"]) and torch.equal(a["action"][1:], b["action"][1:])

    # round trips: in memory and through the store's files, into a buffer built either way
    for src, kw in ((newest, {}), (stored, {"store": tmp_path / "buffer"})):
        again = ReplayBuffer(70, horizon=3, batch_size=64, seed=0, **kw)
        again.load_state_dict(src.state_dict())
        assert again.frames == 3
        ref = ReplayBuffer(70, horizon=3, batch_size=64, seed=0)
        ref.load_state_dict(whole.state_dict())
        _batches_equal(ref, again)


def test_whole_stacks_of_earlier_checkpoints_and_other_pixels_stay_whole():
    """A checkpoint of an earlier version (whole stacks, no "frames") keeps its layout in a frames=3 buffer; a
    first episode whose images are not frame stacks makes the buffer store them whole; in a buffer storing
    newest frames a later episode that is not a stack is refused."""
    old = ReplayBuffer(60, horizon=3, batch_size=16, seed=2)
    old.add(pixel_episode(20, 0))
    state = old.state_dict()
    del state["frames"]
    resumed = ReplayBuffer(60, horizon=3, batch_size=16, seed=9, frames=3)
    resumed.load_state_dict(state)
    assert resumed.frames == 1
    resumed.add(pixel_episode(10, 1))  # stored whole, like the rest
    old.add(pixel_episode(10, 1))
    _batches_equal(old, resumed)

    other = pixel_episode(20, 2)
    other["obs"] = torch.randint(0, 256, other["obs"].shape, dtype=torch.uint8)
    buf = ReplayBuffer(60, horizon=3, batch_size=16, frames=3)
    buf.add(other)
    assert buf.frames == 1 and buf._data["obs"].shape[1] == 9

    buf = ReplayBuffer(60, horizon=3, batch_size=16, frames=3)
    buf.add(pixel_episode(10, 3))
    with pytest.raises(ValueError, match="not such stacks"):
        buf.add(other)
