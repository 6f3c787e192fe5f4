"""Multitask datasets on disk: one episode-store layout for replay buffers and datasets, the checks of
``tdmpc2 dataset info``, conversion of the released chunks (``tdmpc2 dataset convert``) and export of online runs
(``tdmpc2 dataset export``).

An *episode store* is the folder :class:`~tdmpc2.buffer.ReplayBuffer` writes with ``save_buffer=true``
(``<run>/buffer``)::

    store.json        {"capacity": R, "fields": {key: [dtype, shape of one row]}}
    <key>.bin         one raw C-order array (R, *shape) per field
    row_episode.bin   int64 (R,): the episode id + 1 of each row (0: never written)

A *dataset* is an episode store whose R rows are all used, episode after episode (one episode = one dataset row
of the released data, spec §3.4), plus::

    episodes.npy      int64 (E, 3): first row, number of rows and task id of each episode
    weights.npy       float64 (E,), optional: each episode's sampling weight in (0, 1]; only in exports whose runs
                      were stopped and resumed: the part of an episode a stop cut short is drawn by its share of
                      a whole row, as the run's own replay buffer drew it (absent: every row counts as whole)
    dataset.json      task set, its task names, padded dims, row length, counts and where the data came from
    check.json        the result of the full value check, with the size and mtime of every file it read

Its fields are ``obs`` (R, D) and ``action`` (R, A) in their source's float dtype, zero-padded to the set's
largest dims; ``reward`` (R,) float; ``terminated`` (R,) uint8; ``task`` (R,) int16 (the set's task id, equal
within an episode). Step 0 of an episode holds its first observation; its action, reward and terminated are
dummies (zero in exported data), which sampling never reads. Offline training maps the files
(``np.memmap``) instead of loading them, so a dataset may be larger than the RAM.
"""

from __future__ import annotations

import json
import mmap
import os
import shutil
import sys
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import torch

from . import tasks as T
from .config import ConfigError

if TYPE_CHECKING:
    from .buffer import ReplayBuffer
    from .config import Config
    from .envs import EnvSpec

STORE_META = "store.json"
DATASET_META = "dataset.json"
INDEX_FILE = "episodes.npy"
WEIGHTS_FILE = "weights.npy"
CHECK_FILE = "check.json"
DATASET_FORMAT = "tdmpc2-dataset"
DATASET_VERSION = 1
REQUIRED = ("obs", "action", "reward", "task")
FIELDS = ("obs", "action", "reward", "terminated", "task")
# Rows per checked/written block: bounds the memory of checks and conversions (obs of mt30: 25 MB per block).
BLOCK_ROWS = 1 << 18
MAX_SHOWN = 20  # problems listed in an error message


# -- task sets -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SetFacts:
    """What a dataset of a task set must look like: task names (ids are their positions), each task's own obs and
    action dims (D_i, A_i), the padded dims (D, A) and the row length of the released data (None: any)."""

    name: str
    tasks: tuple[str, ...]
    obs_dims: np.ndarray
    action_dims: np.ndarray
    obs_dim: int
    action_dim: int
    row_length: int | None


def set_facts(name: str) -> SetFacts:
    """The facts of task set ``name``, from :func:`tdmpc2.tasks.task_set_facts` (the one place that knows them)."""
    if name not in T.TASK_SETS and not name.startswith("set:"):
        raise DatasetError(f"task={name!r} is not a task set: use {', '.join(T.TASK_SETS)} or set:<task>,<task>,...")
    try:
        facts = T.task_set_facts(name)
    except (KeyError, ValueError) as e:  # a set of your own with an unknown task, or tasks without static dims
        raise DatasetError(f"task={name}: {e.args[0] if e.args else e}") from None
    from .offline import ROW_LENGTH

    return SetFacts(name=name, tasks=tuple(facts["tasks"]), obs_dims=np.asarray(facts["obs_dims"], np.int64),
                    action_dims=np.asarray(facts["action_dims"], np.int64), obs_dim=int(facts["obs_dim"]),
                    action_dim=int(facts["action_dim"]), row_length=ROW_LENGTH.get(name))


def facts_from_spec(name: str, spec: EnvSpec) -> SetFacts:
    """:func:`set_facts`, or for a set of your own whose tasks have no static dims the facts its env reports (each
    task's obs dim is then taken as the padded one: the obs padding is not checked)."""
    try:
        return set_facts(name)
    except DatasetError:
        from .offline import ROW_LENGTH

        n, dim = len(spec.tasks), int(spec.obs_shape[0])
        acts = spec.action_dims or (spec.action_dim,) * n
        return SetFacts(name=name, tasks=tuple(spec.tasks), obs_dims=np.full(n, dim, np.int64),
                        action_dims=np.asarray(acts, np.int64), obs_dim=dim, action_dim=int(spec.action_dim),
                        row_length=ROW_LENGTH.get(name))


def infer_task_set(obs_dim: int, action_dim: int, row_length: int, where: str) -> str:
    """The one known task set whose padded dims and row length fit data of these shapes (DatasetError if none or
    several do: then ``task=`` must say it)."""
    fits = []
    for name in T.TASK_SETS:
        f = set_facts(name)
        if (f.obs_dim, f.action_dim) == (obs_dim, action_dim) and f.row_length in (None, row_length):
            fits.append(name)
    if len(fits) != 1:
        found = "none" if not fits else " and ".join(fits)
        raise DatasetError(f"{where}: obs dim {obs_dim}, action dim {action_dim}, rows of {row_length} steps fit "
                           f"{found} of the task sets {', '.join(T.TASK_SETS)}: give task=SET")
    return fits[0]


# -- problems and checks ---------------------------------------------------------------------------------------
@dataclass
class Problem:
    """One kind of defect in one file and key, at its first occurrence (``row``: the dataset row, i.e. episode,
    within that file; ``step``: the step within the row), with the number of rows that have it."""

    file: str
    key: str
    row: int | None
    step: int | None
    what: str
    count: int = 1

    def __str__(self) -> str:
        where = f"{self.file}, key {self.key!r}"
        if self.row is not None:
            where += f", row {self.row:,}" + (f" step {self.step}" if self.step is not None else "")
        more = f" ({self.count:,} rows like this)" if self.count > 1 else ""
        return f"{where}: {self.what}{more}"


class DatasetError(ConfigError):
    """A dataset that cannot be used; the message (and ``problems``) say what is wrong and where."""

    def __init__(self, message: str, problems: Sequence[Problem] = ()) -> None:
        self.problems = list(problems)
        if self.problems:
            shown = [str(p) for p in self.problems[:MAX_SHOWN]]
            if len(self.problems) > MAX_SHOWN:
                shown.append(f"... and {len(self.problems) - MAX_SHOWN} more")
            message += ":\n  - " + "\n  - ".join(shown)
        super().__init__(message)


def _float_view(a: np.ndarray) -> np.ndarray:
    return a if a.dtype.kind == "f" else a.astype(np.float32)


class DatasetCheck:
    """Checks blocks of whole episodes against a task set and counts what it saw.

    Each :meth:`block` checks: the keys and per-row shapes (padded dims), float obs/action/reward and integer task
    ids, rows of at least 2 steps, one task id per row and within the set, finite values (obs at every step;
    action, reward and terminated after step 0, whose values are dummies), terminated in {0, 1}, and zeros in the
    padded dims beyond each task's own obs and action dims. Problems are kept per (file, key, kind) with the first
    place they occur and a count.

    Non-zero padding is a *warning*, not a problem: the reference trains on a dataset's values as they are, and so
    does this package (the released chunks were not inspected, and a task whose obs dim differs from our table would
    otherwise make a whole released set unloadable). The envs and the planner pad with zeros, so such values are
    seen in training only.
    """

    def __init__(self, facts: SetFacts) -> None:
        self.facts = facts
        n = len(facts.tasks)
        self.episodes_per_task = np.zeros(n, np.int64)
        self.transitions_per_task = np.zeros(n, np.int64)
        self.rows = 0
        self.episodes = 0
        self.lengths: dict[int, int] = {}  # rows per episode -> number of episodes (few distinct values)
        self.dtypes: dict[str, str] = {}
        self._problems: dict[tuple[str, str, str], Problem] = {}
        self._warnings: dict[tuple[str, str, str], Problem] = {}

    @property
    def problems(self) -> list[Problem]:
        return list(self._problems.values())

    @property
    def warnings(self) -> list[Problem]:
        """Findings that do not stop training (non-zero padding)."""
        return list(self._warnings.values())

    @property
    def ok(self) -> bool:
        return not self._problems

    def add(self, file: str, key: str, kind: str, what: str, row: int | None = None, step: int | None = None,
            count: int = 1, warn: bool = False) -> None:
        """Record a problem, or with ``warn`` a warning (kind: a fixed label, so that later blocks add to the count
        of the first)."""
        found = self._warnings if warn else self._problems
        p = found.get((file, key, kind))
        if p is None:
            found[(file, key, kind)] = Problem(file, key, row, step, what, count)
        else:
            p.count += count

    def _flag(self, file: str, key: str, kind: str, bad: np.ndarray, ep: np.ndarray, starts: np.ndarray,
              first_row: int, what: str, warn: bool = False) -> int | None:
        """Record rows ``bad`` (bool (R,)) as one problem (or warning) at the first of them; returns that row
        (None: none)."""
        hits = np.flatnonzero(bad)
        if len(hits) == 0:
            return None
        r = int(hits[0])
        e = int(ep[r])
        self.add(file, key, kind, what, first_row + e, r - int(starts[e]), len(hits), warn)
        return r

    def block(self, file: str, data: Mapping[str, np.ndarray], lens: np.ndarray, first_row: int = 0) -> bool:
        """Check ``data``: (R, ...) arrays of whole episodes with ``lens`` rows each (sum R), the first of them
        dataset row ``first_row`` of ``file`` (for the messages). Returns False when the keys, shapes or dtypes
        are unusable (then nothing else is checked or counted)."""
        f = self.facts
        lens = np.asarray(lens, np.int64)
        n_ep, n_rows = len(lens), int(lens.sum())
        missing = [k for k in REQUIRED if k not in data]
        if missing:
            self.add(file, missing[0], "missing", f"missing key(s) {', '.join(missing)}; a dataset needs "
                     f"{', '.join(REQUIRED)} (terminated is optional)")
            return False
        shaped = True
        for k, dim in (("obs", f.obs_dim), ("action", f.action_dim)):
            a = data[k]
            if a.ndim != 2 or a.shape[0] != n_rows or a.shape[1] != dim:
                self.add(file, k, "shape", f"rows of shape {tuple(a.shape[1:])}, expected ({dim},): task set "
                         f"{f.name} pads {k} to {dim}", first_row)
                shaped = False
        for k in ("reward", "task", "terminated"):
            if k in data and tuple(data[k].shape) != (n_rows,):
                self.add(file, k, "shape", f"shape {tuple(data[k].shape)}, expected one value per step", first_row)
                shaped = False
        for k in ("obs", "action", "reward"):
            if data[k].dtype.kind != "f":
                self.add(file, k, "dtype", f"dtype {data[k].dtype}, expected a float dtype")
                shaped = False
        if data["task"].dtype.kind not in "iu":
            self.add(file, "task", "dtype", f"dtype {data['task'].dtype}, expected integer task ids")
            shaped = False
        if not shaped:
            return False
        for k, v in data.items():
            self.dtypes.setdefault(k, str(v.dtype))
        self.rows += n_rows
        self.episodes += n_ep
        for length, count in zip(*np.unique(lens, return_counts=True), strict=True):
            self.lengths[int(length)] = self.lengths.get(int(length), 0) + int(count)
        short = np.flatnonzero(lens < 2)
        if len(short):
            self.add(file, "obs", "short", f"a row of {int(lens[short[0]])} step(s): rows need at least 2 (an "
                     "observation and one transition)", first_row + int(short[0]), None, len(short))
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
        ep = np.repeat(np.arange(n_ep), lens)
        first = np.zeros(n_rows, bool)
        first[starts[lens > 0]] = True
        later = ~first
        n = len(f.tasks)
        task = data["task"].astype(np.int64)
        t0 = task[np.minimum(starts, max(n_rows - 1, 0))] if n_rows else np.zeros(n_ep, np.int64)
        self._flag(file, "task", "mixed", task != t0[ep], ep, starts, first_row,
                   "the task id changes within the row (a row is one episode of one task)")
        out = np.flatnonzero((t0 < 0) | (t0 >= n))
        if len(out):
            self.add(file, "task", "range", f"task id {int(t0[out[0]])} is not in task set {f.name} (ids 0.."
                     f"{n - 1})", first_row + int(out[0]), None, len(out))
        valid = (t0 >= 0) & (t0 < n)
        tc = np.clip(t0, 0, n - 1)
        np.add.at(self.episodes_per_task, tc[valid], 1)
        np.add.at(self.transitions_per_task, tc[valid], np.maximum(lens[valid] - 1, 0))

        obs = _float_view(data["obs"])
        self._flag(file, "obs", "nonfinite", ~np.isfinite(obs).all(axis=1), ep, starts, first_row, "NaN or inf")
        for k in ("action", "reward", "terminated"):
            if k in data:
                v = _float_view(data[k])
                fin = np.isfinite(v) if v.ndim == 1 else np.isfinite(v).all(axis=1)
                self._flag(file, k, "nonfinite", ~fin & later, ep, starts, first_row, "NaN or inf")
        if "terminated" in data:
            v = _float_view(data["terminated"])
            self._flag(file, "terminated", "binary", later & (v != 0) & (v != 1) & np.isfinite(v), ep, starts,
                       first_row, "terminated is not 0 or 1")
        # Padding: dims beyond the task's own are zero (NaN counts as non-zero), as the envs and models pad them;
        # anything else is a warning (see the class docstring).
        for k, own_dims, rows in (("obs", f.obs_dims, np.ones(n_rows, bool)), ("action", f.action_dims, later)):
            v = _float_view(data[k])
            own = own_dims[tc][ep]
            beyond = np.arange(v.shape[1])[None, :] >= own[:, None]
            bad = ((v != 0) & beyond).any(axis=1) & rows & valid[ep]
            r = self._flag(file, k, "padding", bad, ep, starts, first_row, "", warn=True)
            if r is not None:
                p = self._warnings[(file, k, "padding")]
                if not p.what:
                    dim = int(np.flatnonzero((v[r] != 0) & beyond[r])[0])
                    p.what = (f"non-zero value {float(v[r, dim]):g} in padded dim {dim}: {f.tasks[tc[ep[r]]]} "
                              f"has {int(own[r])} {k} dims")
        return True

    def raise_if_bad(self, what: str) -> None:
        if not self.ok:
            raise DatasetError(f"{what} is not a valid dataset of task set {self.facts.name}", self.problems)

    def summary(self) -> str:
        """A readable account of what was checked: counts per task, row lengths, dtypes and the result."""
        f = self.facts
        lines = [f"task set {f.name}: {len(f.tasks)} tasks, obs padded to {f.obs_dim}, action padded to "
                 f"{f.action_dim}" + (f", rows of {f.row_length} steps in the released data" if f.row_length else "")]
        trans = int(self.transitions_per_task.sum())
        lengths = ", ".join(f"{c:,} x {n}" for n, c in sorted(self.lengths.items())[:6])
        if len(self.lengths) > 6:
            lengths += f", ... ({len(self.lengths)} lengths, {min(self.lengths)}..{max(self.lengths)})"
        lines.append(f"{self.episodes:,} rows (episodes), {self.rows:,} steps, {trans:,} transitions; steps per "
                     f"row: {lengths or 'none'}")
        if self.dtypes:
            lines.append("dtypes: " + ", ".join(f"{k} {v}" for k, v in self.dtypes.items()))
        present = np.flatnonzero(self.episodes_per_task)
        lines.append(f"tasks with data: {len(present)} of {len(f.tasks)}")
        if len(present):
            lines.append(f"  {'id':>3}  {'task':<26} {'obs':>4} {'act':>4} {'rows':>10} {'transitions':>13}")
        for i in present:
            lines.append(f"  {i:>3}  {f.tasks[i]:<26} {int(f.obs_dims[i]):>4} {int(f.action_dims[i]):>4} "
                         f"{int(self.episodes_per_task[i]):>10,} {int(self.transitions_per_task[i]):>13,}")
        absent = [f.tasks[i] for i in range(len(f.tasks)) if not self.episodes_per_task[i]]
        if absent and len(present):
            lines.append(textwrap.fill(f"tasks without data ({len(absent)}): {', '.join(absent)}", 118,
                                       subsequent_indent="  "))
        if self.ok:
            lines.append("check: ok (shapes, dtypes, task ids, row boundaries, finite values"
                         + (")" if self._warnings else ", zero padding)"))
        else:
            lines.append(f"check: {len(self._problems)} problem(s)")
            lines += [f"  - {p}" for p in self.problems[:MAX_SHOWN]]
        if self._warnings:
            lines.append(self.warning_text())
        return "\n".join(lines)

    def warning_text(self) -> str:
        """The warnings as lines for the console ('' when none)."""
        if not self._warnings:
            return ""
        lines = [f"warning: {len(self._warnings)} finding(s) that do not stop training (training uses the values "
                 "as they are, as the reference does; the environments pad with zeros):"]
        lines += [f"  - {p}" for p in self.warnings[:MAX_SHOWN]]
        return "\n".join(lines)


def _numpy(t: torch.Tensor) -> np.ndarray:
    """A CPU tensor as a NumPy array without a copy (bfloat16, which NumPy lacks, as float32)."""
    if t.dtype == torch.bfloat16:
        t = t.float()
    return t.detach().cpu().numpy()


def chunk_blocks(file: str, chunk: Mapping[str, torch.Tensor], facts: SetFacts, check: DatasetCheck,
                 rows: int | None = None) -> list[tuple[int, dict[str, np.ndarray], np.ndarray]] | None:
    """A released-format chunk (``(N, T, ...)`` tensors) as blocks of whole rows for :meth:`DatasetCheck.block`:
    ``[(first row, {key: (n*T, ...) array}, lens)]`` (views, no copies); None after recording a shape problem.
    ``rows``: only the first this many rows."""
    missing = [k for k in REQUIRED if k not in chunk]
    if missing:
        check.add(file, missing[0], "missing", f"missing key(s) {', '.join(missing)}; a dataset needs "
                  f"{', '.join(REQUIRED)} (terminated is optional)")
        return None
    n, t = chunk["reward"].shape[:2] if chunk["reward"].ndim >= 2 else (len(chunk["reward"]), 0)
    expect = {"obs": (n, t, facts.obs_dim), "action": (n, t, facts.action_dim), "reward": (n, t), "task": (n, t),
              "terminated": (n, t)}
    bad = [k for k, shape in expect.items() if k in chunk and tuple(chunk[k].shape) != shape]
    if bad or chunk["reward"].ndim != 2:
        for k in bad or ["reward"]:
            check.add(file, k, "shape", f"shape {tuple(chunk[k].shape)}, expected {expect[k]} (rows, steps"
                      + (", dims" if len(expect[k]) == 3 else "") + f") for task set {facts.name}")
        return None
    n = n if rows is None else min(n, rows)
    per = max(1, BLOCK_ROWS // max(t, 1))
    out = []
    for lo in range(0, n, per):
        hi = min(n, lo + per)
        block = {k: _numpy(v[lo:hi]).reshape((hi - lo) * t, *v.shape[2:]) for k, v in chunk.items() if k in FIELDS}
        out.append((lo, block, np.full(hi - lo, t, np.int64)))
    return out


def check_chunk(file: str, chunk: Mapping[str, torch.Tensor], facts: SetFacts, check: DatasetCheck,
                rows: int | None = None) -> None:
    """Run the dataset check over one released-format chunk (its first ``rows`` rows)."""
    for lo, block, lens in chunk_blocks(file, chunk, facts, check, rows) or []:
        check.block(file, block, lens, lo)


# -- episode stores --------------------------------------------------------------------------------------------
class EpisodeStore:
    """Read access to an episode store folder (see the module docstring): each field read in row ranges with
    plain file reads (:meth:`read`, for scans: nothing stays mapped) or mapped whole (:meth:`tensor`, for
    sampling: the OS pages in what is read)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        meta_path = self.path / STORE_META
        if not meta_path.is_file():
            raise DatasetError(f"{self.path} is not an episode store: it has no {STORE_META}")
        try:
            meta = json.loads(meta_path.read_text())
            self.capacity = int(meta["capacity"])
            self.fields: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
                k: (np.dtype(d), tuple(int(s) for s in shape)) for k, (d, shape) in meta["fields"].items()}
        except (ValueError, KeyError, TypeError) as e:
            raise DatasetError(f"{meta_path} cannot be read as an episode store description: {e}") from None
        problems = []
        for k in self.fields:
            f = self.file(k)
            need = self.capacity * self.row_bytes(k)
            size = f.stat().st_size if f.is_file() else -1
            if size < need:
                have = "is missing" if size < 0 else f"has {size:,} bytes"
                problems.append(Problem(str(f), k, None, None, f"the file {have}; {STORE_META} says {self.capacity:,} "
                                        f"rows of {self.row_bytes(k)} bytes = {need:,} bytes"))
        if problems:
            raise DatasetError(f"the episode store {self.path} is incomplete", problems)

    def file(self, key: str) -> Path:
        return self.path / f"{key}.bin"

    def row_bytes(self, key: str) -> int:
        dtype, shape = self.fields[key]
        return dtype.itemsize * int(np.prod(shape, dtype=np.int64))

    def read(self, key: str, lo: int, hi: int, keep_cached: bool = True) -> np.ndarray:
        """Rows ``lo:hi`` of ``key`` as a fresh (hi - lo, *shape) array. ``keep_cached=False``: then drop those
        bytes from the OS page cache (a scan of a dataset larger than the RAM would only evict useful pages)."""
        dtype, shape = self.fields[key]
        count = (hi - lo) * int(np.prod(shape, dtype=np.int64))
        with open(self.file(key), "rb") as f:
            out = np.fromfile(f, dtype=dtype, count=count, offset=lo * self.row_bytes(key))
            if not keep_cached and hasattr(os, "posix_fadvise"):
                os.posix_fadvise(f.fileno(), lo * self.row_bytes(key), len(out) * dtype.itemsize,
                                 os.POSIX_FADV_DONTNEED)
        return out.reshape(hi - lo, *shape)

    def tensor(self, key: str, rows: int | None = None) -> torch.Tensor:
        """The first ``rows`` (default all) rows of ``key`` as a tensor over a private (copy-on-write) mapping of
        its file: nothing is read until sampled. Marked for random access: sampling reads scattered rows, and the
        OS's read-ahead would read (and map) large neighbourhoods of each."""
        dtype, shape = self.fields[key]
        n = self.capacity if rows is None else rows
        nbytes = n * self.row_bytes(key)
        if nbytes == 0:
            return torch.from_numpy(np.zeros((0, *shape), dtype))
        with open(self.file(key), "rb") as f:
            mm = mmap.mmap(f.fileno(), nbytes, access=mmap.ACCESS_COPY)
        if hasattr(mmap, "MADV_RANDOM"):
            mm.madvise(mmap.MADV_RANDOM)
        return torch.from_numpy(np.frombuffer(mm, dtype=dtype).reshape(n, *shape))  # the array keeps mm open

    def run_episodes(self) -> np.ndarray:
        """(E, 2) first row and length of each episode of a replay buffer's store, in the order added, from
        ``row_episode`` (read in blocks). Episodes whose first rows were overwritten by later ones (the buffer
        is FIFO) are left out: an online episode's step 0 has a NaN action, and a surviving tail has none."""
        runs: list[tuple[int, int, int]] = []  # (episode id, first row, rows)
        cur_id, cur_start, last = -1, 0, None
        step = BLOCK_ROWS * 4
        for lo in range(0, self.capacity, step):
            ids = self.read("row_episode", lo, min(self.capacity, lo + step))
            if last is None:
                cur_id, last = int(ids[0]), ids[0]
            for b in np.flatnonzero(np.diff(ids, prepend=last)).tolist():
                runs.append((cur_id, cur_start, lo + b - cur_start))
                cur_id, cur_start = int(ids[b]), lo + b
            last = ids[-1]
        if last is not None:
            runs.append((cur_id, cur_start, self.capacity - cur_start))
        runs = [r for r in runs if r[0] > 0]  # id 0: rows never written
        runs.sort()
        keep = []
        for _, start, n in runs:
            a0 = self.read("action", start, start + 1)
            if np.isnan(a0).all():
                keep.append((start, n))
        return np.asarray(keep, np.int64).reshape(-1, 2)


def is_dataset(path: str | Path | None) -> bool:
    """Whether ``path`` holds a dataset in the episode-store layout (``tdmpc2 dataset convert/export``)."""
    return path is not None and (Path(path) / DATASET_META).is_file() and (Path(path) / STORE_META).is_file()


@dataclass
class Dataset:
    """An opened dataset: its store, ``dataset.json``, ``episodes.npy`` (E, 3) = (first row, rows, task) and the
    sampling weights (E,) of ``weights.npy`` (all 1 without one)."""

    path: Path
    store: EpisodeStore
    meta: dict[str, Any]
    index: np.ndarray
    facts: SetFacts
    weights: np.ndarray

    @property
    def starts(self) -> np.ndarray:
        return self.index[:, 0]

    @property
    def lens(self) -> np.ndarray:
        return self.index[:, 1]

    @property
    def rows(self) -> int:
        return self.store.capacity


def open_dataset(path: str | Path, task_set: str | SetFacts | None = None) -> Dataset:
    """Open a dataset and check its structure (format, task list, fields and dims, file sizes, the episode index);
    the values are checked by :func:`check_dataset`. ``task_set``: the set it must belong to (a name or its
    facts; default: the set it records)."""
    path = Path(path)
    meta_path = path / DATASET_META
    if not meta_path.is_file():
        raise DatasetError(f"{path} is not a dataset: it has no {DATASET_META} (make one with `tdmpc2 dataset "
                           "convert` or `tdmpc2 dataset export`)")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != DATASET_FORMAT:
        raise DatasetError(f"{meta_path}: format {meta.get('format')!r}, expected {DATASET_FORMAT!r}")
    if int(meta.get("version", 0)) > DATASET_VERSION:
        raise DatasetError(f"{meta_path}: dataset format version {meta['version']}; this tdmpc2 reads up to "
                           f"{DATASET_VERSION}: upgrade")
    if isinstance(task_set, SetFacts):
        facts = task_set
    else:
        recorded = task_set or meta.get("task_set")
        if not recorded:
            raise DatasetError(f"{meta_path}: no task_set recorded; give task=SET")
        facts = set_facts(str(recorded))
    name = facts.name
    where = str(meta_path)
    tasks = tuple(meta.get("tasks", ()))
    if tasks != facts.tasks:
        diff = next((i for i, (a, b) in enumerate(zip(tasks, facts.tasks, strict=False)) if a != b),
                    min(len(tasks), len(facts.tasks)))
        theirs = tasks[diff] if diff < len(tasks) else "(end)"
        ours = facts.tasks[diff] if diff < len(facts.tasks) else "(end)"
        raise DatasetError(f"{where}: the dataset was made for task set {meta.get('task_set')!r} ({len(tasks)} "
                           f"tasks), not {name} ({len(facts.tasks)} tasks): task id {diff} is {theirs!r} there and "
                           f"{ours!r} in {name}")
    store = EpisodeStore(path)
    problems = []
    expect = {"obs": (facts.obs_dim,), "action": (facts.action_dim,), "reward": (), "terminated": (), "task": (),
              "row_episode": ()}
    for k, shape in expect.items():
        if k not in store.fields:
            problems.append(Problem(str(path / STORE_META), k, None, None, "field missing"))
        elif store.fields[k][1] != shape:
            problems.append(Problem(str(store.file(k)), k, None, None, f"rows of shape {store.fields[k][1]}, "
                                    f"expected {shape} for task set {name}"))
    index_path = path / INDEX_FILE
    index = np.zeros((0, 3), np.int64)
    if not index_path.is_file():
        problems.append(Problem(str(index_path), "index", None, None, "file missing"))
    else:
        index = np.load(index_path)
        if index.ndim != 2 or index.shape[1] != 3:
            problems.append(Problem(str(index_path), "index", None, None, f"shape {index.shape}, expected (E, 3)"))
            index = np.zeros((0, 3), np.int64)
    if len(index):
        starts, lens, tasks_ = index[:, 0], index[:, 1], index[:, 2]
        ends = starts + lens
        gap = np.flatnonzero(starts != np.concatenate([[0], ends[:-1]]))
        if len(gap):
            e = int(gap[0])
            problems.append(Problem(str(index_path), "index", e, None, f"row starts at storage row {int(starts[e]):,},"
                                    f" expected {int(np.concatenate([[0], ends])[e]):,} (rows are stored one after "
                                    "another)", len(gap)))
        if int(ends[-1]) != store.capacity:
            problems.append(Problem(str(index_path), "index", None, None, f"the rows cover {int(ends[-1]):,} "
                                    f"storage rows, {STORE_META} has {store.capacity:,}"))
        bad = np.flatnonzero((tasks_ < 0) | (tasks_ >= len(facts.tasks)))
        if len(bad):
            problems.append(Problem(str(index_path), "index", int(bad[0]), None, f"task id {int(tasks_[bad[0]])} "
                                    f"is not in task set {name} (ids 0..{len(facts.tasks) - 1})", len(bad)))
    elif not problems:
        problems.append(Problem(str(index_path), "index", None, None, "the dataset has no rows"))
    weights = np.ones(len(index), np.float64)
    weights_path = path / WEIGHTS_FILE
    if weights_path.is_file():
        w = np.load(weights_path)
        if w.shape != (len(index),):
            problems.append(Problem(str(weights_path), "weights", None, None, f"shape {w.shape}, expected "
                                    f"({len(index)},): one weight per dataset row of {INDEX_FILE}"))
        else:
            bad = np.flatnonzero(~((w > 0) & (w <= 1)))
            if len(bad):
                problems.append(Problem(str(weights_path), "weights", int(bad[0]), None,
                                        f"weight {float(w[bad[0]])!r}; sampling weights are in (0, 1]", len(bad)))
            else:
                weights = w.astype(np.float64)
    if problems:
        raise DatasetError(f"{path} is not a valid dataset of task set {name}", problems)
    return Dataset(path, store, meta, index.astype(np.int64), facts, weights)


def _episode_blocks(lens: np.ndarray, limit: int = BLOCK_ROWS) -> list[tuple[int, int]]:
    """Consecutive episode ranges [a, b) of at most ``limit`` rows each (at least one episode)."""
    out, a, rows = [], 0, 0
    for i, n in enumerate(lens.tolist()):
        if rows and rows + n > limit:
            out.append((a, i))
            a, rows = i, 0
        rows += n
    if a < len(lens):
        out.append((a, len(lens)))
    return out


def check_dataset(ds: Dataset, progress: bool = False) -> DatasetCheck:
    """The full value check of a dataset (every row, in blocks read with plain file reads, so memory stays at a
    few blocks however large it is); also that every row's ``task`` and ``row_episode`` agree with the index.
    Records the result in ``check.json`` when it passes (see :func:`check_is_current`)."""
    from .logger import CountProgress

    check = DatasetCheck(ds.facts)
    blocks = _episode_blocks(ds.lens)
    bar = CountProgress(len(blocks), "checking dataset block", enabled=progress)
    where = str(ds.path)
    keys = [k for k in FIELDS if k in ds.store.fields]
    for done, (a, b) in enumerate(blocks, 1):
        lo, hi = int(ds.starts[a]), int(ds.starts[b - 1] + ds.lens[b - 1])
        data = {k: ds.store.read(k, lo, hi, keep_cached=False) for k in keys}
        lens = ds.lens[a:b]
        ep = np.repeat(np.arange(b - a), lens)
        starts = ds.starts[a:b] - lo
        check._flag(where, "task", "index", data["task"].astype(np.int64) != ds.index[a:b, 2][ep], ep, starts, a,
                    f"the task id differs from the one in {INDEX_FILE}")
        row_ep = ds.store.read("row_episode", lo, hi, keep_cached=False)
        check._flag(where, "row_episode", "boundary", row_ep != ep + a + 1, ep, starts, a,
                    f"the episode id does not match the row boundaries of {INDEX_FILE}")
        check.block(where, data, lens, a)
        if done % 20 == 0 or done == len(blocks):
            bar.update(done, f"{hi:,} of {ds.rows:,} steps")
    if check.ok:
        _write_stamp(ds.path, check)
    return check


def _file_stamps(path: Path) -> dict[str, list[int]]:
    names = [*sorted(p.name for p in path.iterdir() if p.suffix == ".bin"), STORE_META, INDEX_FILE, WEIGHTS_FILE,
             DATASET_META]
    return {n: [(path / n).stat().st_size, (path / n).stat().st_mtime_ns] for n in names if (path / n).is_file()}


def _write_stamp(path: Path, check: DatasetCheck) -> None:
    """check.json: the passed check and the files it covered (a read-only dataset simply keeps none)."""
    stamp = {"version": DATASET_VERSION, "ok": True, "rows": check.rows, "episodes": check.episodes,
             "warnings": check.warning_text(), "files": _file_stamps(path)}
    try:
        (path / CHECK_FILE).write_text(json.dumps(stamp, indent=1) + "\n")
    except OSError:
        pass


def check_is_current(path: str | Path) -> bool:
    """Whether ``check.json`` records a passed full check of exactly the files there now (same sizes and mtimes);
    a changed, added or removed file makes it stale."""
    path = Path(path)
    try:
        stamp = json.loads((path / CHECK_FILE).read_text())
    except (OSError, ValueError):
        return False
    return bool(stamp.get("ok")) and stamp.get("files") == _file_stamps(path)


def load_buffer(cfg: Config, spec: EnvSpec, max_rows: int | None = None) -> ReplayBuffer:
    """The dataset in ``cfg.data_dir`` as a replay buffer over its memory-mapped files (no copy into memory).

    The structure is checked every time; the full value check runs when ``check.json`` is not current (a dataset
    written by ``tdmpc2 dataset convert/export`` or checked by ``tdmpc2 dataset info`` has a current one).
    Sampling is exactly that of the in-memory path: the same episodes and lengths give the same batches."""
    from .buffer import ReplayBuffer

    ds = open_dataset(cfg.data_dir or "", facts_from_spec(cfg.task, spec))
    if (ds.facts.obs_dim, ds.facts.action_dim) != (spec.obs_shape[0], spec.action_dim):
        raise DatasetError(f"{ds.path}: obs/action dims {ds.facts.obs_dim}/{ds.facts.action_dim}, the environment "
                           f"of {cfg.task} has {spec.obs_shape[0]}/{spec.action_dim}")
    if not check_is_current(ds.path):
        check = check_dataset(ds, progress=cfg.progress)
        check.raise_if_bad(str(ds.path))
        warned = check.warning_text()
    else:
        warned = json.loads((ds.path / CHECK_FILE).read_text()).get("warnings", "")
    if warned:
        from .logger import note_once

        note_once(f"dataset-warnings:{ds.path}", f"{ds.path}: {warned}")
    n_ep = len(ds.index) if max_rows is None else min(len(ds.index), max_rows)
    if n_ep < 1:
        raise DatasetError(f"{ds.path}: max_rows={max_rows} leaves no dataset rows to train on")
    rows = int(ds.starts[n_ep - 1] + ds.lens[n_ep - 1])
    data = {k: ds.store.tensor(k, rows) for k in FIELDS}
    weights = None if (ds.weights == 1).all() else ds.weights[:n_ep]
    return ReplayBuffer.from_storage(data, ds.starts[:n_ep], ds.lens[:n_ep], cfg.horizon, cfg.batch_size,
                                     sampling=cfg.buffer_sampling, seed=cfg.seed, weights=weights)


def describe_source(data_dir: str | Path | None) -> str:
    """How offline training reads ``data_dir``, for its startup line."""
    if is_dataset(data_dir):
        return f"memory-mapped from the dataset {data_dir}"
    return f"in memory from the *.pt chunks in {data_dir} (`tdmpc2 dataset convert` makes a memory-mapped copy)"


# -- writing ---------------------------------------------------------------------------------------------------
class DatasetWriter:
    """Writes a dataset block by block (whole episodes), checking each block as it is written, into
    ``.<name>.partial`` next to ``out``, renamed to ``out`` by :meth:`close` when every check passed (a failed or
    interrupted write leaves no dataset behind). Memory: one block."""

    def __init__(self, out: str | Path, facts: SetFacts, overwrite: bool = False) -> None:
        self.out = Path(out)
        if self.out.exists() and not (self.out.is_dir() and not any(self.out.iterdir())):
            if not overwrite:
                raise DatasetError(f"out={self.out} exists: choose another folder or give overwrite=true")
            if not is_dataset(self.out):
                raise DatasetError(f"out={self.out} exists and is not a dataset: overwrite=true replaces datasets "
                                   "only; choose another folder")
        self.facts = facts
        self.tmp = self.out.parent / f".{self.out.name}.partial"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        self.check = DatasetCheck(facts)
        self._files: dict[str, IO[bytes]] = {}
        self._dtypes: dict[str, np.dtype] = {}
        self._index: list[np.ndarray] = []
        self._weights: list[np.ndarray] = []
        self.rows = 0
        self.episodes = 0

    def _open(self, data: Mapping[str, np.ndarray]) -> None:
        for k in ("obs", "action", "reward"):
            self._dtypes[k] = data[k].dtype
        self._dtypes.update(terminated=np.dtype(np.uint8), task=np.dtype(np.int16), row_episode=np.dtype(np.int64))
        self._files = {k: open(self.tmp / f"{k}.bin", "wb") for k in self._dtypes}  # closed in close()

    def add(self, data: Mapping[str, np.ndarray], lens: np.ndarray, file: str, first_row: int = 0,
            weights: np.ndarray | None = None) -> None:
        """Append whole episodes: (R, ...) arrays (``terminated`` optional: zeros) with ``lens`` rows each; ``file``
        and ``first_row`` name where they came from in problem messages; ``weights`` (E,): their sampling
        weights in (0, 1] (default 1: whole rows)."""
        from .buffer import sampling_weights

        lens = np.asarray(lens, np.int64)
        w = sampling_weights(weights, len(lens))
        if not self.check.block(file, data, lens, first_row):
            return  # unusable block: nothing to write (close() reports why)
        if not self._files:
            self._open(data)
        for k in ("obs", "action", "reward"):
            if data[k].dtype != self._dtypes[k]:
                raise DatasetError(f"{file}: {k} is {data[k].dtype} after {self._dtypes[k]} in earlier data; a "
                                   "dataset has one dtype per key")
        n_rows = int(lens.sum())
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
        term = data.get("terminated")
        values = {**{k: data[k] for k in ("obs", "action", "reward", "task")},
                  "terminated": np.zeros(n_rows, np.uint8) if term is None else np.nan_to_num(term),
                  "row_episode": np.repeat(np.arange(self.episodes, self.episodes + len(lens)) + 1, lens)}
        for k, f in self._files.items():
            np.ascontiguousarray(values[k], dtype=self._dtypes[k]).tofile(f)
        task0 = np.asarray(data["task"], np.int64)[starts] if n_rows else np.zeros(0, np.int64)
        self._index.append(np.stack([starts + self.rows, lens, task0], axis=1))
        self._weights.append(w)
        self.rows += n_rows
        self.episodes += len(lens)

    def abort(self) -> None:
        for f in self._files.values():
            f.close()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def close(self, sources: list[dict[str, Any]]) -> DatasetCheck:
        """Finish: raise DatasetError (and write nothing) if a check failed or nothing was added, else write the
        index, store.json, dataset.json and check.json and move the folder to ``out``."""
        for file in self._files.values():
            file.flush()
            os.fsync(file.fileno())  # check.json vouches for these bytes: have them on disk first
            file.close()
        if not self.check.ok:
            self.abort()
            raise DatasetError("the data does not make a valid dataset of task set "
                               f"{self.facts.name}; nothing was written", self.check.problems)
        if self.rows == 0:
            self.abort()
            raise DatasetError("no episodes to write; nothing was written")
        f = self.facts
        np.save(self.tmp / INDEX_FILE, np.concatenate(self._index))
        weights = np.concatenate(self._weights)
        cut = int((weights < 1).sum())
        if cut:  # written only where needed: a dataset of whole rows is the plain layout of every earlier version
            np.save(self.tmp / WEIGHTS_FILE, weights)
        store = {"capacity": self.rows,
                 "fields": {k: [str(d), list(self._shape(k))] for k, d in self._dtypes.items()}}
        (self.tmp / STORE_META).write_text(json.dumps(store, indent=1) + "\n")
        meta = {"format": DATASET_FORMAT, "version": DATASET_VERSION, "task_set": f.name, "tasks": list(f.tasks),
                "obs_dim": f.obs_dim, "action_dim": f.action_dim, "row_length": f.row_length,
                "rows": self.episodes, "steps": self.rows,
                "episodes_per_task": {f.tasks[i]: int(c) for i, c in enumerate(self.check.episodes_per_task) if c},
                "weighted_rows": cut, "sources": sources}
        (self.tmp / DATASET_META).write_text(json.dumps(meta, indent=1) + "\n")
        _write_stamp(self.tmp, self.check)
        if self.out.exists():
            shutil.rmtree(self.out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.tmp, self.out)
        # mtimes survive the rename, so the stamp stays current
        self.check.dtypes = {k: str(d) for k, d in self._dtypes.items() if k != "row_episode"}  # as stored
        return self.check

    def _shape(self, key: str) -> tuple[int, ...]:
        return {"obs": (self.facts.obs_dim,), "action": (self.facts.action_dim,)}.get(key, ())


# -- convert ---------------------------------------------------------------------------------------------------
def load_chunk_mapped(path: str | Path) -> dict[str, torch.Tensor]:
    """A ``.pt`` chunk with its tensors memory-mapped where the file format allows (``torch.load(mmap=True)``;
    files saved by the zip serialization of torch >= 1.6), else loaded."""
    from .offline import load_chunk

    return load_chunk(path, mmap=True)


def convert(src: str | Path, out: str | Path, task_set: str | None = None, overwrite: bool = False,
            progress: bool = True) -> DatasetCheck:
    """``tdmpc2 dataset convert``: the released ``*.pt`` chunks of ``src`` (sorted by name) into one dataset at
    ``out``, one block of rows at a time (each chunk is memory-mapped where its format allows), keeping the float
    dtypes; every block is checked on the way."""
    from .logger import CountProgress

    src = Path(src)
    files = sorted(src.glob("*.pt")) if src.is_dir() else [src]
    if not files or not files[0].is_file():
        raise DatasetError(f"{src} has no *.pt dataset chunks")
    first = load_chunk_mapped(files[0])
    if task_set is None:
        shape = tuple(first["obs"].shape)
        if len(shape) != 3 or first["action"].ndim != 3:
            raise DatasetError(f"{files[0]}: obs {shape}, expected (rows, steps, dims); give task=SET")
        task_set = infer_task_set(shape[2], int(first["action"].shape[2]), shape[1], str(files[0]))
    facts = set_facts(task_set)
    writer = DatasetWriter(out, facts, overwrite=overwrite)
    bar = CountProgress(len(files), "converting chunk", enabled=progress)
    try:
        for done, f in enumerate(files, 1):
            chunk = first if done == 1 else load_chunk_mapped(f)
            for lo, block, lens in chunk_blocks(str(f), chunk, facts, writer.check) or []:
                writer.add(block, lens, str(f), lo)
            del chunk
            bar.update(done, f"{writer.episodes:,} rows, {writer.rows:,} steps")
        return writer.close([{"kind": "chunks", "path": str(src.resolve()), "files": [p.name for p in files]}])
    except BaseException:
        writer.abort()
        raise


# -- export ----------------------------------------------------------------------------------------------------
def _segments(n: int, row_length: int | None) -> list[tuple[int, int]]:
    """Row ranges of an episode of ``n`` rows cut into dataset rows of at most ``row_length`` rows; consecutive
    ones share a step (the last observation of one is the first of the next), as the mt80 data cuts episodes."""
    if row_length is None or n <= row_length:
        return [(0, n)]
    out, s = [], 0
    while s < n - 1:
        e = min(s + row_length, n)
        out.append((s, e))
        s = e - 1
    return out


class _Exporter:
    """Pads, cuts and collects the episodes of one source into blocks for a :class:`DatasetWriter`."""

    def __init__(self, writer: DatasetWriter, row_length: int | None) -> None:
        self.writer, self.row_length = writer, row_length
        self.facts = writer.facts
        self._pending: list[dict[str, np.ndarray]] = []
        self._pending_weights: list[float] = []
        self._rows = 0
        self._first = 0
        self.file = ""
        self.tid = 0  # task id of the current source
        self.source_rows = 0  # dataset rows written from the current source

    def start(self, file: str, task: str, obs_dim: int, action_dim: int) -> int:
        """Begin a source of task ``task`` with (unpadded or padded) dims; returns the task id in the set."""
        self.flush()
        f = self.facts
        try:
            tid = T.task_index(f.tasks, task)
        except ValueError as e:
            raise DatasetError(f"{file}: {e} (task set {f.name})") from None
        own_obs, own_act = int(f.obs_dims[tid]), int(f.action_dims[tid])
        if not own_obs <= obs_dim <= f.obs_dim or not own_act <= action_dim <= f.action_dim:
            raise DatasetError(f"{file}: {task} has obs/action dims {obs_dim}/{action_dim}; task set {f.name} has "
                               f"{own_obs}/{own_act} for it (padded {f.obs_dim}/{f.action_dim})")
        self.file, self.tid, self.source_rows, self._first = file, tid, 0, 0
        return tid

    def episode(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, terminated: np.ndarray,
                cut_of: int | None = None) -> None:
        """One episode of T+1 rows in the buffer's layout (row 0: first observation, dummy action/reward).
        ``cut_of``: the episode was cut short by a stop and a whole one has this many steps; its rows then weigh
        their steps / those of a whole row (a whole row: ``row_length - 1`` steps, or a whole episode's)."""
        f = self.facts
        n = len(obs)
        full = None
        if cut_of is not None:
            full = cut_of if self.row_length is None else min(cut_of, self.row_length - 1)
        pad_obs = np.zeros((n, f.obs_dim), np.float32)
        pad_obs[:, :obs.shape[1]] = obs
        pad_act = np.zeros((n, f.action_dim), np.float32)
        pad_act[:, :action.shape[1]] = action
        rew = np.asarray(reward, np.float32).copy()
        term = np.asarray(terminated, np.float32).copy()
        for s, e in _segments(n, self.row_length):
            seg: dict[str, np.ndarray] = {"obs": pad_obs[s:e], "action": pad_act[s:e].copy(), "reward": rew[s:e].copy(),
                   "terminated": term[s:e].copy(), "task": np.full(e - s, self.tid, np.int16)}
            # step 0 of a dataset row: its action/reward are dummies; zeros (not the buffer's NaN) keep them clean
            seg["action"][0], seg["reward"][0], seg["terminated"][0] = 0.0, 0.0, 0.0
            self._pending.append(seg)
            self._pending_weights.append(1.0 if full is None else min(1.0, max(e - s - 1, 1) / full))
            self._rows += e - s
            self.source_rows += 1
        if self._rows >= BLOCK_ROWS:
            self.flush()

    def flush(self) -> None:
        if not self._pending:
            return
        lens = np.array([len(p["obs"]) for p in self._pending], np.int64)
        data = {k: np.concatenate([p[k] for p in self._pending]) for k in self._pending[0]}
        self.writer.add(data, lens, self.file, self._first, np.asarray(self._pending_weights))
        self._first += len(lens)
        self._pending, self._pending_weights, self._rows = [], [], 0


def _run_config(run: Path) -> tuple[Path, dict[str, Any]]:
    """(run dir, its config.json) for a run folder or its ``buffer`` folder."""
    if (run / STORE_META).is_file() and not (run / "config.json").is_file():
        run = run.parent
    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise DatasetError(f"runs: {run} has no config.json (give the folder of a finished online run)")
    return run, json.loads(cfg_path.read_text())


def _single_task(where: str, saved: Mapping[str, Any]) -> str:
    task = str(saved.get("task"))
    if task in T.TASK_SETS or task.startswith("set:") or saved.get("multitask"):
        raise DatasetError(f"{where}: task={task} is a task set; export takes single-task runs and checkpoints")
    if saved.get("obs", "state") != "state":
        raise DatasetError(f"{where}: obs={saved.get('obs')}; task-set datasets hold state observations")
    return task


def export_run(ex: _Exporter, run: Path) -> dict[str, Any]:
    """Every episode of a finished run's saved replay buffer (``<run>/buffer``, save_buffer=true) into the export."""
    run, saved = _run_config(run)
    task = _single_task(str(run), saved)
    store_dir = run / "buffer"
    if not (store_dir / STORE_META).is_file():
        raise DatasetError(f"runs: {run} has no saved replay buffer ({store_dir}/{STORE_META}); it was trained "
                           "with save_buffer=false: export fresh rollouts with checkpoints=... episodes=N instead")
    store = EpisodeStore(store_dir)
    for k in ("obs", "action", "reward", "terminated"):
        if k not in store.fields or len(store.fields[k][1]) != (1 if k in ("obs", "action") else 0):
            raise DatasetError(f"{store_dir}: field {k} missing or not state-shaped ({store.fields.get(k)})")
    ex.start(str(store_dir), task, store.fields["obs"][1][0], store.fields["action"][1][0])
    from .buffer import cut_short

    episodes = store.run_episodes()
    length = _episode_length(task, episodes)
    cut = 0
    for s, n in episodes.tolist():
        term = store.read("terminated", s, s + n)
        is_cut = length is not None and bool(cut_short(np.array([n - 1]), term[-1:] > 0, length)[0])
        cut += is_cut
        ex.episode(store.read("obs", s, s + n), store.read("action", s, s + n), store.read("reward", s, s + n),
                   term, cut_of=length if is_cut else None)
    rows = ex.source_rows
    ex.flush()
    return {"kind": "run", "path": str(run.resolve()), "task": task, "episodes": len(episodes), "rows": rows,
            "cut_episodes": cut}


def _episode_length(task: str, episodes: np.ndarray) -> int | None:
    """Steps of a whole episode of a run's task: the paper's tasks' known length, else the longest stored
    episode's (a run's episodes end by termination or at the task's time limit). None: the run stored none."""
    facts = T.static_task_facts(task)
    if facts is not None:
        return facts[2]
    return int(episodes[:, 1].max()) - 1 if len(episodes) else None


def export_rollouts(ex: _Exporter, ckpt_path: Path, episodes: int, seed: int, explore: bool,
                    device: str) -> dict[str, Any]:
    """``episodes`` fresh episodes of a checkpoint acting with its planner (``explore``: with the training-time
    exploration noise; else as in evaluation) into the export; env ``i`` is reset with seed ``seed + i``."""
    from . import checkpoint as ckpt_io
    from .agent import TDMPC2
    from .config import Config, parse_overrides
    from .envs import make_env
    from .runs import set_seed, to_tensor

    ckpt = ckpt_io.load_file(ckpt_path)
    saved = ckpt.get("config")
    if not saved:
        raise DatasetError(f"checkpoints: {ckpt_path} records no configuration (an official checkpoint): export "
                           "takes checkpoints written by tdmpc2 train")
    task = _single_task(str(ckpt_path), saved)
    # dtype and fused kernels follow this machine (config.FAST_KEYS: recorded resolved for the machine that trained)
    cfg = parse_overrides([], base=Config.from_saved(saved), device=device, dtype="auto", fused_kernels=None,
                          compile=False, progress=False, seed=seed)
    set_seed(seed)
    env, spec = make_env(cfg, seed=seed)
    agent = TDMPC2(cfg, spec)
    ckpt_io.check_compatible(ckpt, cfg, agent.model)
    agent.model.load_state_dict(ckpt["agent"]["model"])
    if "scale" in ckpt["agent"]:
        agent.scale.load_state_dict(ckpt["agent"]["scale"])
    ex.start(str(ckpt_path), task, spec.obs_shape[0], spec.action_dim)
    # A finetuned multitask model is task-conditioned: its one task has id 0.
    options = {"task": 0} if spec.multitask else None
    task_t = torch.zeros(1, dtype=torch.long) if spec.multitask else None
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i, options=options)
        rows: dict[str, list[Any]] = {"obs": [np.asarray(obs, np.float32)],
                                      "action": [np.zeros(spec.action_dim, np.float32)],
                                      "reward": [0.0], "terminated": [0.0]}
        done, t = False, 0
        while not done:
            a = agent.act(to_tensor(obs).unsqueeze(0), t0=t == 0, eval_mode=not explore, task=task_t)[0].numpy()
            obs, reward, terminated, truncated, _ = env.step(a)
            rows["obs"].append(np.asarray(obs, np.float32))
            rows["action"].append(a.astype(np.float32))
            rows["reward"].append(float(reward))
            rows["terminated"].append(float(terminated))
            done, t = bool(terminated or truncated), t + 1
        ex.episode(np.stack(rows["obs"]), np.stack(rows["action"]), np.asarray(rows["reward"]),
                   np.asarray(rows["terminated"]))
    env.close()
    n = ex.source_rows
    ex.flush()
    return {"kind": "rollouts", "path": str(Path(ckpt_path).resolve()), "task": task, "episodes": episodes,
            "rows": n, "seed": seed, "explore": explore}


def export(task_set: str, out: str | Path, runs: Sequence[str | Path] = (), checkpoints: Sequence[str | Path] = (),
           episodes: int = 10, seed: int = 1, explore: bool = False, row_length: int | str | None = "auto",
           overwrite: bool = False, device: str = "auto", progress: bool = True) -> DatasetCheck:
    """``tdmpc2 dataset export``: the saved replay buffers of ``runs`` and ``episodes`` fresh rollouts of each of
    ``checkpoints`` into one dataset of ``task_set`` at ``out``: obs and actions zero-padded to the set's dims,
    task ids the set's, episodes cut into rows of ``row_length`` steps ("auto": the released data's, 501 for
    mt30 and 101 for mt80; None: whole episodes)."""
    from .logger import CountProgress

    if not runs and not checkpoints:
        raise DatasetError("export needs runs=DIR[,DIR...] and/or checkpoints=FILE[,FILE...]")
    facts = set_facts(task_set)
    length = facts.row_length if row_length == "auto" else row_length
    if isinstance(length, str) or (length is not None and length < 2):
        raise DatasetError(f"row_length={row_length!r}: expected auto, none or an integer >= 2")
    writer = DatasetWriter(out, facts, overwrite=overwrite)
    ex = _Exporter(writer, length)
    sources = []
    bar = CountProgress(len(runs) + len(checkpoints), "exported", enabled=progress)
    try:
        for r in runs:
            sources.append(export_run(ex, Path(r)))
            bar.update(len(sources), f"{sources[-1]['task']}: {sources[-1]['rows']:,} rows")
        for c in checkpoints:
            sources.append(export_rollouts(ex, Path(c), episodes, seed, explore, device))
            bar.update(len(sources), f"{sources[-1]['task']}: {sources[-1]['rows']:,} rows")
        return writer.close(sources)
    except BaseException:
        writer.abort()
        raise


# -- info ------------------------------------------------------------------------------------------------------
def info(path: str | Path, task_set: str | None = None, progress: bool = True) -> tuple[str, bool]:
    """``tdmpc2 dataset info``: check a dataset (episode-store layout) or a folder / file of ``*.pt`` chunks in
    full and return (readable summary, ok)."""
    path = Path(path)
    if is_dataset(path):
        ds = open_dataset(path, task_set)
        check = check_dataset(ds, progress=progress)
        head = (f"{path}: dataset (episode store, memory-mapped in training), {ds.rows:,} steps in "
                f"{len(ds.index):,} rows; made from " + ", ".join(
                    f"{s.get('kind')} {s.get('path')}" for s in ds.meta.get("sources", [])))
        cut = int((ds.weights < 1).sum())
        if cut:
            head += (f"\n{cut:,} row(s) are parts of episodes a stopped run cut short; sampling draws each by its "
                     f"share of a whole row (mean weight {ds.weights[ds.weights < 1].mean():.2f}, {WEIGHTS_FILE})")
        return head + "\n" + check.summary(), check.ok
    if path.is_dir() and (path / STORE_META).is_file():
        raise DatasetError(f"{path} is a replay buffer store, not a dataset: turn its run into one with "
                           f"`tdmpc2 dataset export task=SET runs={path.parent} out=DIR`")
    files = sorted(path.glob("*.pt")) if path.is_dir() else [path]
    if not files or not files[0].is_file():
        raise DatasetError(f"{path} is neither a dataset nor a folder of *.pt chunks")
    from .logger import CountProgress

    first = load_chunk_mapped(files[0])
    if task_set is None:
        o, a = first["obs"], first["action"]
        if o.ndim != 3 or a.ndim != 3:
            raise DatasetError(f"{files[0]}, key 'obs': shape {tuple(o.shape)}, expected (rows, steps, dims)")
        task_set = infer_task_set(int(o.shape[2]), int(a.shape[2]), int(o.shape[1]), str(files[0]))
    check = DatasetCheck(set_facts(task_set))
    bar = CountProgress(len(files), "checking chunk", enabled=progress)
    for done, f in enumerate(files, 1):
        chunk = first if done == 1 else load_chunk_mapped(f)
        check_chunk(str(f), chunk, check.facts, check)
        del chunk
        bar.update(done)
    head = f"{path}: {len(files)} *.pt chunk(s), loaded into memory in training"
    return head + "\n" + check.summary(), check.ok


# -- command line ----------------------------------------------------------------------------------------------
SUBCOMMANDS = ("info", "convert", "export")
_TRUE, _FALSE = {"true", "1", "yes", "on"}, {"false", "0", "no", "off"}


def _parse(sub: str, args: Sequence[str]) -> tuple[list[str], dict[str, str]]:
    """Positional arguments and key=value pairs of ``tdmpc2 dataset <sub>``; unknown keys are errors."""
    from .usage import dataset_keys_for

    allowed = dataset_keys_for(sub)
    pos, keys = [], {}
    for a in args:
        if "=" not in a:
            pos.append(a)
            continue
        k, v = a.removeprefix("--").split("=", 1)
        if k not in allowed:
            from .config import _closest

            raise ConfigError(f"dataset {sub}: unknown key {k!r}.{_closest(k, list(allowed))} Keys: "
                              f"{', '.join(allowed)}")
        keys[k] = v
    return pos, keys


def _bool(key: str, text: str) -> bool:
    if text.lower() in _TRUE:
        return True
    if text.lower() in _FALSE:
        return False
    raise ConfigError(f"{key}={text!r}: expected true or false")


def _int(key: str, text: str, low: int) -> int:
    try:
        v = int(text.replace("_", ""))
    except ValueError:
        raise ConfigError(f"{key}={text!r}: expected an integer") from None
    if v < low:
        raise ConfigError(f"{key}={v} must be >= {low}")
    return v


def _list(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def main(args: Sequence[str]) -> int:
    """``tdmpc2 dataset {info,convert,export} ...``; returns the exit status (1: the dataset check failed)."""
    from .usage import command_help

    if not args or args[0] not in SUBCOMMANDS:
        given = f"unknown subcommand {args[0]!r}; " if args else ""
        print(f"error: {given}use one of: {', '.join(SUBCOMMANDS)}\n\n{command_help('dataset')}", file=sys.stderr)
        return 2
    sub, rest = args[0], list(args[1:])
    pos, keys = _parse(sub, rest)
    progress = _bool("progress", keys.get("progress", "true"))
    task = keys.get("task")
    if sub == "info":
        if len(pos) + ("path" in keys) != 1:
            raise ConfigError("dataset info takes one PATH (a dataset folder, a folder of *.pt chunks or a chunk)")
        path = keys.get("path") or pos[0]
        text, ok = info(path, task, progress=progress)
        print(text)
        return 0 if ok else 1
    overwrite = _bool("overwrite", keys.get("overwrite", "false"))
    if sub == "convert":
        src = keys.get("src") or (pos.pop(0) if pos else None)
        out = keys.get("out") or (pos.pop(0) if pos else None)
        if src is None or out is None or pos:
            raise ConfigError("dataset convert takes SRC (a folder of *.pt chunks) and DST (the new dataset folder)")
        check = convert(src, out, task, overwrite=overwrite, progress=progress)
        print(f"wrote {out}: {check.episodes:,} rows, {check.rows:,} steps\n{check.summary()}")
        return 0
    if pos:
        raise ConfigError(f"dataset export takes key=value arguments only, got {pos[0]!r}")
    if task is None or "out" not in keys:
        raise ConfigError("dataset export needs task=SET and out=DIR (and runs=... and/or checkpoints=...)")
    length_text = keys.get("row_length", "auto").lower()
    length: int | str | None = ("auto" if length_text == "auto" else None if length_text == "none"
                                else _int("row_length", length_text, 2))
    check = export(task, keys["out"], runs=_list(keys.get("runs", "")),
                   checkpoints=_list(keys.get("checkpoints", "")),
                   episodes=_int("episodes", keys.get("episodes", "10"), 1),
                   seed=_int("seed", keys.get("seed", "1"), 0),
                   explore=_bool("explore", keys.get("explore", "false")), row_length=length, overwrite=overwrite,
                   device=keys.get("device", "auto"), progress=progress)
    print(f"wrote {keys['out']}: {check.episodes:,} rows, {check.rows:,} steps\n{check.summary()}")
    return 0
