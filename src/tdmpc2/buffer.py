"""Episode replay buffer with sub-trajectory (slice) sampling (spec §6.2).

Episodes are stored contiguously in preallocated row storage (FIFO over rows). An episode of T agent steps has
T+1 rows: row 0 holds the first observation with NaN action/reward, row t holds (obs_t, a_{t-1}, r_{t-1},
terminated_{t-1}). Slices of H+1 rows never cross an episode boundary, so truncation never leaks into a target,
and ``terminated`` is kept per step.
"""

from __future__ import annotations

import numpy as np
import torch

from .agent import Batch


def _float32(x: torch.Tensor) -> torch.Tensor:
    """Batches are float32 whatever precision floating data is stored in (pixels stay uint8)."""
    return x.float() if x.is_floating_point() and x.dtype != torch.float32 else x


class ReplayBuffer:
    """Args:
        capacity: storage rows.
        horizon: H; sampled slices have H+1 rows.
        batch_size: number of slices per batch.
        sampling: "trajectory" (reference/torchrl SliceSampler: episode uniformly, then a start uniformly) or
            "window" (uniform over all valid windows, so long and short episodes are sampled by their size).
        seed: seed of the sampling RNG.
    """

    def __init__(self, capacity: int, horizon: int, batch_size: int, sampling: str = "trajectory", seed: int = 0):
        self.capacity = int(capacity)
        self.horizon = horizon
        self.batch_size = batch_size
        self.sampling = sampling
        self.rng = np.random.default_rng(seed)
        self._data: dict[str, torch.Tensor] | None = None
        self._cursor = 0  # next row to write
        # Per stored episode: start row, number of rows, global episode id.
        self._starts = np.zeros(0, dtype=np.int64)
        self._lens = np.zeros(0, dtype=np.int64)
        self._ids = np.zeros(0, dtype=np.int64)
        self.num_episodes = 0  # episodes ever added
        self.num_rows_added = 0

    @classmethod
    def from_episodes(
        cls, data: dict[str, torch.Tensor], horizon: int, batch_size: int, sampling: str = "trajectory", seed: int = 0
    ) -> ReplayBuffer:
        """A full buffer over N equal-length episodes given as (N, T, ...) tensors (an offline dataset), adopting
        their storage without a copy where the tensors are contiguous. Keys as for :meth:`add`."""
        n, t = data["obs"].shape[:2]
        if any(tuple(v.shape[:2]) != (n, t) for v in data.values()):
            raise ValueError("all dataset tensors need the same (episodes, steps) leading shape")
        buf = cls(n * t, horizon, batch_size, sampling=sampling, seed=seed)
        buf._data = {k: v.reshape(n * t, *v.shape[2:]) for k, v in data.items()}
        buf._starts = np.arange(n, dtype=np.int64) * t
        buf._lens = np.full(n, t, dtype=np.int64)
        buf._ids = np.arange(n, dtype=np.int64)
        buf.num_episodes, buf.num_rows_added, buf._cursor = n, n * t, n * t
        return buf

    def __len__(self) -> int:
        """Stored rows."""
        return int(self._lens.sum())

    @property
    def num_stored_episodes(self) -> int:
        return len(self._starts)

    def _allocate(self, episode: dict[str, torch.Tensor]) -> None:
        self._data = {
            k: torch.empty((self.capacity, *v.shape[1:]), dtype=v.dtype) for k, v in episode.items()
        }

    def add(self, episode: dict[str, torch.Tensor]) -> None:
        """Add one finished episode: tensors with T+1 rows (keys obs, action, reward, terminated[, task])."""
        n = int(episode["obs"].shape[0])
        if n > self.capacity:
            raise ValueError(f"episode of {n} rows does not fit a buffer of {self.capacity} rows")
        if any(int(v.shape[0]) != n for v in episode.values()):
            raise ValueError("all episode tensors need the same number of rows")
        if self._data is None:
            self._allocate(episode)
        if self._cursor + n > self.capacity:
            self._cursor = 0  # keep episodes contiguous: wrap before, not across, the end of storage
        lo, hi = self._cursor, self._cursor + n
        # Evict stored episodes that overlap the rows about to be written (FIFO).
        keep = (self._starts + self._lens <= lo) | (self._starts >= hi)
        self._starts, self._lens, self._ids = self._starts[keep], self._lens[keep], self._ids[keep]
        for k, v in episode.items():
            self._data[k][lo:hi] = v
        self._starts = np.append(self._starts, lo)
        self._lens = np.append(self._lens, n)
        self._ids = np.append(self._ids, self.num_episodes)
        self.num_episodes += 1
        self.num_rows_added += n
        self._cursor = hi

    def episodes(self) -> list[dict[str, torch.Tensor]]:
        """The stored episodes, oldest first, each as a dict of its T+1 rows (views into the storage)."""
        if self._data is None:
            return []
        return [{k: v[self._starts[i]:self._starts[i] + self._lens[i]] for k, v in self._data.items()}
                for i in np.argsort(self._ids)]

    def can_sample(self) -> bool:
        return bool((self._lens >= self.horizon + 1).any())

    def sample_indices(self) -> np.ndarray:
        """(H+1, B) row indices of B slices."""
        windows = self._lens - self.horizon  # valid start positions per episode
        valid = np.flatnonzero(windows > 0)
        if len(valid) == 0:
            raise RuntimeError(f"no stored episode has the {self.horizon + 1} rows a slice needs")
        if self.sampling == "window":
            p = windows[valid] / windows[valid].sum()
            ep = self.rng.choice(valid, size=self.batch_size, p=p)
        else:
            ep = valid[self.rng.integers(0, len(valid), size=self.batch_size)]
        start = self._starts[ep] + self.rng.integers(0, windows[ep])
        return (start[None, :] + np.arange(self.horizon + 1)[:, None]).astype(np.int64)

    def sample(self) -> Batch:
        """A time-major Batch: obs (H+1, B, ...), action/reward/terminated (H, B, ...), task (B,) or None."""
        assert self._data is not None
        idx = torch.from_numpy(self.sample_indices())
        d = self._data
        obs = _float32(d["obs"][idx])
        act_idx = idx[1:]
        task = d["task"][idx[0]] if "task" in d else None
        return Batch(
            obs=obs,
            action=_float32(d["action"][act_idx]),
            reward=_float32(d["reward"][act_idx]).unsqueeze(-1),
            terminated=_float32(d["terminated"][act_idx]).unsqueeze(-1),
            task=task,
        )

    # -- checkpointing ---------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        used = int(self._starts.max() + self._lens[self._starts.argmax()]) if len(self._starts) else 0
        return {
            "capacity": self.capacity,
            "data": None if self._data is None else {k: v[:used].clone() for k, v in self._data.items()},
            "cursor": self._cursor,
            "starts": self._starts.copy(),
            "lens": self._lens.copy(),
            "ids": self._ids.copy(),
            "num_episodes": self.num_episodes,
            "num_rows_added": self.num_rows_added,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        if state["data"] is not None:
            self._allocate({k: v[:1] for k, v in state["data"].items()})
            for k, v in state["data"].items():
                self._data[k][: len(v)] = v
        self._cursor = state["cursor"]
        self._starts, self._lens, self._ids = state["starts"], state["lens"], state["ids"]
        self.num_episodes, self.num_rows_added = state["num_episodes"], state["num_rows_added"]
        self.rng.bit_generator.state = state["rng"]
