"""Episode replay buffer with sub-trajectory (slice) sampling (spec §6.2).

Episodes are stored contiguously in preallocated row storage (FIFO over rows). An episode of T agent steps has
T+1 rows: row 0 holds the first observation with NaN action/reward, row t holds (obs_t, a_{t-1}, r_{t-1},
terminated_{t-1}). Slices of H+1 rows never cross an episode boundary, so truncation never leaks into a target,
and ``terminated`` is kept per step.

With ``store=DIR`` the row storage is memory-mapped files in ``DIR`` (``<key>.bin`` plus ``row_episode.bin``, the
episode id + 1 of each row; ``store.json`` describes them): an episode is on disk as soon as it is added, and a
checkpoint records only the small index (:meth:`state_dict`), so it costs the new rows, not the whole buffer. On
resume :meth:`load_state_dict` maps the files again and keeps each indexed episode whose rows still carry its id
(after a SIGKILL a run may have overwritten the oldest ones after its last checkpoint; those are dropped).

Pixel observations are stacks of the last k frames (obs=rgb: k = 3, (3k, H, W) uint8, the first frame repeated
at reset). With ``frames=k`` the buffer stores only each row's newest frame (C, H, W) and rebuilds the stacks
when it samples, from the rows before in the same episode (the episode's first row standing in for frames before
it): k times less memory and disk for the same batches. Each episode is checked to be such a stack when added.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any, Literal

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
            In "trajectory" sampling an episode can carry a weight below 1 (:meth:`add`): the part of an episode
            that a stopped run cut short, so that resuming does not sample its steps more often than others.
        seed: seed of the sampling RNG.
        store: folder for memory-mapped storage (see the module docstring); None: storage in memory.
        frames: k > 1: observations are stacks of k frames, stored as their newest frame (module docstring).
            Decided by the first episode: if its observations are not such stacks, they are stored whole.
    """

    def __init__(self, capacity: int, horizon: int, batch_size: int, sampling: str = "trajectory", seed: int = 0,
                 store: str | Path | None = None, frames: int = 1):
        self.capacity = int(capacity)
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        self.frames = int(frames)
        self.store = None if store is None else Path(store)
        self._maps: dict[str, np.memmap] = {}
        self._inodes: dict[str, int] = {}  # store only: the inode each file was mapped from (see flush)
        self._fields: dict[str, tuple[str, list[int]]] = {}
        self._meta_text = ""
        self._row_episode: torch.Tensor | None = None  # store only: episode id + 1 per row (0: never written)
        self.dropped_on_load = 0  # episodes of a loaded index whose rows had been overwritten
        self.has_weights = True  # False after loading a checkpoint that recorded no sampling weights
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
        self._weights = np.zeros(0, dtype=np.float64)  # "trajectory" sampling weight per episode (1: a whole one)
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
        rows = {k: v.reshape(n * t, *v.shape[2:]) for k, v in data.items()}
        return cls.from_storage(rows, np.arange(n, dtype=np.int64) * t, np.full(n, t, dtype=np.int64), horizon,
                                batch_size, sampling=sampling, seed=seed)

    @classmethod
    def from_storage(
        cls, data: dict[str, torch.Tensor], starts: np.ndarray, lens: np.ndarray, horizon: int, batch_size: int,
        sampling: str = "trajectory", seed: int = 0, weights: np.ndarray | None = None,
    ) -> ReplayBuffer:
        """A full buffer over row storage ``data`` ((R, ...) tensors, e.g. memory-mapped dataset files, adopted
        as they are) holding E episodes at rows ``starts[i]:starts[i] + lens[i]``; ``weights`` (E,) in (0, 1]:
        their "trajectory" sampling weights (see :meth:`add`; default: all whole)."""
        rows = int(next(iter(data.values())).shape[0])
        if any(int(v.shape[0]) != rows for v in data.values()):
            raise ValueError("all dataset tensors need the same number of rows")
        buf = cls(rows, horizon, batch_size, sampling=sampling, seed=seed)
        buf._data = dict(data)
        buf._starts = np.asarray(starts, dtype=np.int64).copy()
        buf._lens = np.asarray(lens, dtype=np.int64).copy()
        n = len(buf._starts)
        buf._ids = np.arange(n, dtype=np.int64)
        buf._weights = sampling_weights(weights, n)
        buf.num_episodes, buf.num_rows_added, buf._cursor = n, int(buf._lens.sum()), rows
        return buf

    def __len__(self) -> int:
        """Stored rows."""
        return int(self._lens.sum())

    @property
    def num_stored_episodes(self) -> int:
        return len(self._starts)

    def _allocate(self, episode: dict[str, torch.Tensor], reopen: bool = False) -> None:
        """Storage for ``capacity`` rows shaped like ``episode``'s: in memory, or the store's files (created empty,
        as sparse files; ``reopen``: map the existing files of a resumed run)."""
        if self.store is None:
            self._data = {
                k: torch.empty((self.capacity, *v.shape[1:]), dtype=v.dtype) for k, v in episode.items()
            }
            return
        fields = {k: (str(v.numpy().dtype), list(v.shape[1:])) for k, v in episode.items()}
        fields["row_episode"] = ("int64", [])
        meta: dict[str, Any] = {"capacity": self.capacity, "fields": fields}
        if self.frames > 1:  # obs rows hold the newest frame of stacks of this many (see the module docstring)
            meta["frames"] = self.frames
        self.store.mkdir(parents=True, exist_ok=True)
        meta_path = self.store / "store.json"
        if reopen:
            found = json.loads(meta_path.read_text()) if meta_path.is_file() else None
            files = [self.store / f"{k}.bin" for k in fields]
            if found is None or found["fields"] != json.loads(json.dumps(fields)) \
                    or not all(f.is_file() for f in files):
                raise FileNotFoundError(f"the replay buffer store {self.store} is missing or does not match the "
                                        "checkpoint")
            # A resumed run with a larger capacity (a longer `steps`) grows the files (rows keep their places, so
            # the index stays valid); a smaller one keeps the store's.
            self.capacity = meta["capacity"] = max(self.capacity, found["capacity"])
            for f, (dtype, shape) in zip(files, fields.values(), strict=True):
                size = self.capacity * np.dtype(dtype).itemsize * int(np.prod(shape, dtype=np.int64))
                if f.stat().st_size < size:
                    os.truncate(f, size)
        self._maps = {}
        self._fields = fields
        mode: Literal["r+", "w+"] = "r+" if reopen else "w+"
        for k in fields:
            self._map(k, mode)
        self._meta_text = json.dumps(meta, indent=1) + "\n"
        meta_path.write_text(self._meta_text)
        self._adopt_maps()

    def _map(self, key: str, mode: Literal["r+", "w+"]) -> None:
        assert self.store is not None
        path = self.store / f"{key}.bin"
        dtype, shape = self._fields[key]
        self._maps[key] = np.memmap(path, dtype=np.dtype(dtype), mode=mode, shape=(self.capacity, *shape))
        self._inodes[key] = os.stat(path).st_ino

    def _adopt_maps(self) -> None:
        tensors = {k: torch.from_numpy(m) for k, m in self._maps.items()}
        self._row_episode = tensors.pop("row_episode")
        self._data = tensors

    def flush(self) -> None:
        """Write the store's dirty pages to disk (a checkpoint calls this before recording the index).

        A store file replaced or removed while the run trains (a ``git checkout`` or ``git stash`` of a run folder
        that is committed, a sync tool) would leave this process writing to the old, unlinked file, and the next
        resume would pair the checkpoint's index with someone else's rows. So each file is checked against the one
        mapped: one that changed is written again from memory (atomically) and mapped anew, with a note."""
        for m in self._maps.values():
            m.flush()
        if self.store is None or not self._maps:
            return  # in memory, or nothing allocated yet (no episode added): no files to check
        replaced = []
        for k, m in list(self._maps.items()):
            path = self.store / f"{k}.bin"
            try:
                same = os.stat(path).st_ino == self._inodes[k]
            except FileNotFoundError:
                same = False
            if same:
                continue
            self.store.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp")
            with open(tmp, "wb") as f:
                step = max(1, (64 << 20) // max(1, m[:1].nbytes))  # 64 MiB blocks: a pixel store can be GBs
                for i in range(0, len(m), step):
                    f.write(np.ascontiguousarray(m[i:i + step]).tobytes())
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
            self._map(k, "r+")
            replaced.append(path.name)
        meta_path = self.store / "store.json"
        if not meta_path.is_file() or meta_path.read_text() != self._meta_text:
            from .checkpoint import atomic_write_text

            atomic_write_text(self._meta_text, meta_path)
            replaced.append(meta_path.name)
        if replaced:
            self._adopt_maps()
            print(f"note: replay buffer files {', '.join(replaced)} in {self.store} were replaced or removed while "
                  "this run was training (e.g. by git checkout/stash of the run folder); written again from memory",
                  file=sys.stderr, flush=True)

    def add(self, episode: dict[str, torch.Tensor], weight: float = 1.0) -> None:
        """Add one finished episode: tensors with T+1 rows (keys obs, action, reward, terminated[, task]).

        ``weight`` (0, 1]: its chance of being drawn relative to a whole episode in "trajectory" sampling. A stopped
        run stores the episode in progress with weight (its steps / the task's episode length), and the resumed run
        starts a whole new one: the fragment's steps are then drawn as often as any other episode's steps, as they
        would have been in an episode that went on, instead of as often as a whole episode's (uniform over
        episodes gives each one the same share)."""
        if not 0.0 < weight <= 1.0:
            raise ValueError(f"an episode's sampling weight must be in (0, 1], got {weight}")
        n = int(episode["obs"].shape[0])
        if n > self.capacity:
            raise ValueError(f"episode of {n} rows does not fit a buffer of {self.capacity} rows")
        if any(int(v.shape[0]) != n for v in episode.values()):
            raise ValueError("all episode tensors need the same number of rows")
        if self.frames > 1:
            if _is_frame_stack(episode["obs"], self.frames):
                episode = {**episode, "obs": _newest_frame(episode["obs"], self.frames)}
            elif self._data is None:
                self.frames = 1  # the first episode is not stacks of frames (another env's pixels): stored whole
            else:
                raise ValueError(f"this buffer stores stacks of {self.frames} frames by their newest frame, and this "
                                 "episode's observations are not such stacks")
        if self._data is None:
            self._allocate(episode)
        data = self._data
        assert data is not None  # allocated above
        if self._cursor + n > self.capacity:
            self._cursor = 0  # keep episodes contiguous: wrap before, not across, the end of storage
        lo, hi = self._cursor, self._cursor + n
        # Evict stored episodes that overlap the rows about to be written (FIFO).
        keep = (self._starts + self._lens <= lo) | (self._starts >= hi)
        self._starts, self._lens, self._ids = self._starts[keep], self._lens[keep], self._ids[keep]
        self._weights = self._weights[keep]
        for k, v in episode.items():
            data[k][lo:hi] = v
        if self._row_episode is not None:
            self._row_episode[lo:hi] = self.num_episodes + 1
        self._starts = np.append(self._starts, lo)
        self._lens = np.append(self._lens, n)
        self._ids = np.append(self._ids, self.num_episodes)
        self._weights = np.append(self._weights, float(weight))
        self.num_episodes += 1
        self.num_rows_added += n
        self._cursor = hi

    def infer_cut_weights(self, episode_length: int) -> int:
        """Weights for a buffer from a checkpoint that recorded none (earlier versions): an episode shorter than
        ``episode_length`` steps that did not end terminated can only have been cut short by a stop, so it gets
        the weight :meth:`add` gives such an episode now (steps / episode_length). Returns how many were found."""
        if self._data is None or not len(self._starts):
            return 0
        steps = self._lens - 1
        last = torch.from_numpy(self._starts + self._lens - 1)
        ended_terminated = self._data["terminated"][last].float().numpy().reshape(-1) > 0
        cut = cut_short(steps, ended_terminated, episode_length) & (steps > 0)
        self._weights = np.where(cut, np.maximum(steps, 1) / episode_length, self._weights)
        return int(cut.sum())

    def episodes(self) -> list[dict[str, torch.Tensor]]:
        """The stored episodes, oldest first, each as a dict of its T+1 rows (views into the storage; with
        ``frames`` > 1 the observations are the rebuilt stacks, a copy)."""
        if self._data is None:
            return []
        out = []
        for i in np.argsort(self._ids):
            s, n = int(self._starts[i]), int(self._lens[i])
            ep = {k: v[s:s + n] for k, v in self._data.items()}
            if self.frames > 1:
                rows = torch.arange(s, s + n).view(n, 1)
                ep["obs"] = _stack_frames(self._data["obs"], rows, np.array([s]), self.frames)[:, 0]
            out.append(ep)
        return out

    def can_sample(self) -> bool:
        return bool((self._lens >= self.horizon + 1).any())

    def sample_indices(self) -> np.ndarray:
        """(H+1, B) row indices of B slices."""
        return self._draw()[0]

    def _draw(self) -> tuple[np.ndarray, np.ndarray]:
        """(H+1, B) row indices of B slices and (B,) the first row of each slice's episode."""
        windows = self._lens - self.horizon  # valid start positions per episode
        valid = np.flatnonzero(windows > 0)
        if len(valid) == 0:
            raise RuntimeError(f"no stored episode has the {self.horizon + 1} rows a slice needs")
        if self.sampling == "window":
            p = windows[valid] / windows[valid].sum()
            ep = self.rng.choice(valid, size=self.batch_size, p=p)
        elif (self._weights[valid] == 1.0).all():  # whole episodes only: the reference's uniform draw
            ep = valid[self.rng.integers(0, len(valid), size=self.batch_size)]
        else:
            w = self._weights[valid]
            ep = self.rng.choice(valid, size=self.batch_size, p=w / w.sum())
        first = self._starts[ep]
        start = first + self.rng.integers(0, windows[ep])
        idx: np.ndarray = (start[None, :] + np.arange(self.horizon + 1)[:, None]).astype(np.int64)
        return idx, first

    def sample(self) -> Batch:
        """A time-major Batch: obs (H+1, B, ...), action/reward/terminated (H, B, ...), task (B,) or None."""
        assert self._data is not None
        rows, first = self._draw()
        idx = torch.from_numpy(rows)
        d = self._data
        obs = _float32(d["obs"][idx]) if self.frames == 1 else _stack_frames(d["obs"], idx, first, self.frames)
        act_idx = idx[1:]
        # Datasets on disk keep task ids as int16 and terminated as uint8; batches have long ids and float flags.
        task = d["task"][idx[0]].long() if "task" in d else None
        return Batch(
            obs=obs,
            action=_float32(d["action"][act_idx]),
            reward=_float32(d["reward"][act_idx]).unsqueeze(-1),
            terminated=d["terminated"][act_idx].float().unsqueeze(-1),
            task=task,
        )

    # -- checkpointing ---------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The index (and RNG) of the buffer; with a store the rows stay in its files (flushed here) and
        ``data`` is None, else ``data`` holds a copy of the used rows."""
        used = int(self._starts.max() + self._lens[self._starts.argmax()]) if len(self._starts) else 0
        in_store = self.store is not None
        if in_store:
            self.flush()
        state = {
            "capacity": self.capacity,
            "data": None if self._data is None or in_store else {k: v[:used].clone() for k, v in self._data.items()},
            "cursor": self._cursor,
            "starts": self._starts.copy(),
            "lens": self._lens.copy(),
            "ids": self._ids.copy(),
            "weights": self._weights.copy(),
            "frames": self.frames,
            "num_episodes": self.num_episodes,
            "num_rows_added": self.num_rows_added,
            "rng": self.rng.bit_generator.state,
        }
        if in_store and self._data is not None:
            state["store"] = {k: (str(v.dtype).removeprefix("torch."), list(v.shape[1:]))
                              for k, v in self._data.items()}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`: rows copied from ``data`` (in-memory buffers, and checkpoints of
        earlier versions, which held the rows; into the store if this buffer has one), or the store's files
        mapped again when the state is a store's index."""
        # Storage first: if it cannot be had (a missing store), the buffer stays empty rather than indexing nothing.
        self.capacity = max(self.capacity, int(state["capacity"]))
        # The stored layout is the checkpoint's: earlier versions stored whole frame stacks (frames=1).
        self.frames = int(state.get("frames", 1))
        if state.get("data") is not None:
            self._allocate({k: v[:1] for k, v in state["data"].items()})
            data = self._data
            assert data is not None  # allocated above
            for k, v in state["data"].items():
                data[k][: len(v)] = v
        elif state.get("store") is not None:
            if self.store is None:
                raise ValueError("the checkpoint's replay buffer is in a store folder (save_buffer=true): resume with "
                                 "save_buffer=true to use it")
            like = {k: torch.empty((1, *shape), dtype=getattr(torch, dtype)) for k, (dtype, shape) in
                    state["store"].items()}
            self._allocate(like, reopen=True)
        self._cursor = state["cursor"]
        self._starts, self._lens, self._ids = state["starts"], state["lens"], state["ids"]
        # Checkpoints of earlier versions have no weights: every episode counts as whole (see infer_cut_weights).
        self.has_weights = "weights" in state
        self._weights = np.asarray(state.get("weights", np.ones(len(self._starts))), dtype=np.float64).copy()
        self.num_episodes, self.num_rows_added = state["num_episodes"], state["num_rows_added"]
        self.rng.bit_generator.state = state["rng"]
        if self._row_episode is not None and state.get("data") is not None:
            self._row_episode.zero_()
            for s, n, i in zip(self._starts, self._lens, self._ids, strict=True):
                self._row_episode[s:s + n] = int(i) + 1
        elif self._row_episode is not None:
            ok = np.array([bool((self._row_episode[s:s + n] == int(i) + 1).all())
                           for s, n, i in zip(self._starts, self._lens, self._ids, strict=True)], dtype=bool)
            self.dropped_on_load = int((~ok).sum())
            if self.dropped_on_load:
                self._starts, self._lens, self._ids = self._starts[ok], self._lens[ok], self._ids[ok]
                self._weights = self._weights[ok]


def _newest_frame(obs: torch.Tensor, frames: int) -> torch.Tensor:
    """(T+1, k*C, H, W) stacks -> (T+1, C, H, W), the newest (last) frame of each."""
    c = obs.shape[1] // frames
    return obs[:, -c:]


def _is_frame_stack(obs: torch.Tensor, frames: int) -> bool:
    """Whether an episode's observations (T+1, k*C, H, W) are stacks of the last k frames, oldest first, with the
    first frame standing in before the episode's start (what obs=rgb gives: the first frame repeated at reset)."""
    if obs.ndim != 4 or obs.shape[1] % frames:
        return False
    c, n = obs.shape[1] // frames, obs.shape[0]
    newest = obs[:, -c:]
    for j in range(frames - 1):
        back = frames - 1 - j  # slot j holds the frame this many steps before
        rows = (torch.arange(n) - back).clamp(min=0)
        if not torch.equal(obs[:, j * c:(j + 1) * c], newest[rows]):
            return False
    return True


def _stack_frames(stored: torch.Tensor, idx: torch.Tensor, first: np.ndarray, frames: int) -> torch.Tensor:
    """Frame stacks (H+1, B, k*C, H, W) of rows ``idx`` (H+1, B) from newest-frame storage (R, C, H, W); ``first``
    (B,): the first row of each column's episode, which stands in for frames before it."""
    lo = torch.from_numpy(np.asarray(first, dtype=np.int64)).view(1, -1)
    return torch.cat([stored[torch.maximum(idx - (frames - 1 - j), lo)] for j in range(frames)], dim=2)


def cut_short(steps: np.ndarray, ended_terminated: np.ndarray, episode_length: int) -> np.ndarray:
    """(E,) bool: which stored episodes (``steps`` agent steps each, ``ended_terminated`` at their last step) a
    stop cut short: shorter than the task's ``episode_length`` and not ended by termination. The trainer stores
    such an episode when it stops mid-episode, and the resumed run starts a new one."""
    cut: np.ndarray = (np.asarray(steps) < episode_length) & ~np.asarray(ended_terminated, dtype=bool)
    return cut


def sampling_weights(weights: np.ndarray | None, n: int) -> np.ndarray:
    """``weights`` as (n,) float64 sampling weights, checked to be in (0, 1] (None: n ones, whole episodes)."""
    w = np.ones(n, dtype=np.float64) if weights is None else np.asarray(weights, np.float64).copy()
    if w.shape != (n,) or not ((w > 0) & (w <= 1)).all():
        raise ValueError(f"weights: expected {n} values in (0, 1]")
    return w
