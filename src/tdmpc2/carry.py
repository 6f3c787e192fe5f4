"""Carry a DMControl pixel run's replay buffer without its frames (``tdmpc2 buffer pack|unpack RUN_DIR``).

A pixel run's buffer is mostly frames: obs=rgb stores one 3x64x64 frame per agent step (12 KB), 0.6 GB at 100k
environment frames, against a few bytes per step for everything else. But a DMControl training episode is a
function of its reset seed (the trainer's :func:`runs.reset_seed`) and its actions: MuJoCo's physics and its
renderer are deterministic, so the same seed and actions give the same frames, bit for bit, on the same software.

:func:`pack` writes ``frames.json`` into the buffer folder: for every stored episode its rows, the reset seed that
started it and the SHA-256 of its frames, after replaying it (reset with that seed, step the stored actions,
render) and finding every frame equal to the stored one. The buffer then travels without ``obs.bin`` (copied or
committed without it). :func:`unpack` renders ``obs.bin`` again from ``frames.json`` and the stored actions and
checks each episode's hash; a resumed run whose buffer has ``frames.json`` but no ``obs.bin`` does this by itself.
An episode whose start was overwritten (a full buffer wrapping) cannot be replayed; it is left out (not carried),
and the resumed run drops it as it drops any overwritten episode.

Packing is incremental: episodes already in ``frames.json`` whose frames still hash the same are not replayed
again, so packing a run that goes on costs only its new episodes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

FRAMES_FILE = "frames.json"
FORMAT = 1
# Reset counts tried past the next expected one per env when looking for an episode's reset seed (resets that
# stored no episode: a non-finite first observation with nonfinite=skip_episode, an episode dropped by a kill).
SEED_LOOKAHEAD = 8


class CarryError(RuntimeError):
    """A buffer that cannot be packed or unpacked, with what is wrong."""


@dataclasses.dataclass
class CarryReport:
    """What :func:`pack` or :func:`unpack` did to one buffer folder."""

    store: Path
    episodes: int  # episodes in frames.json
    replayed: int  # episodes replayed (and checked) now
    frames: int  # rows of the carried episodes
    not_carried: int  # episodes that could not be replayed (their start overwritten)
    seconds: float

    def summary(self, verb: str) -> str:
        left = f"; {self.not_carried} overwritten episode(s) not carried" if self.not_carried else ""
        return (f"{verb} {self.store}: {self.episodes} episodes, {self.frames:,} frames ({self.replayed} replayed "
                f"in {self.seconds:.0f} s){left}")


def _store_meta(store: Path) -> dict[str, Any]:
    meta_path = store / "store.json"
    if not meta_path.is_file():
        raise CarryError(f"{store} is not a saved replay buffer (no store.json): train with save_buffer=true")
    meta: dict[str, Any] = json.loads(meta_path.read_text())
    obs = meta["fields"].get("obs")
    if obs is None or obs[0] != "uint8" or len(obs[1]) != 3:
        raise CarryError(f"{store} holds no pixel observations (obs {obs}): only obs=rgb buffers are carried "
                         "without their frames; a state buffer is small enough to copy as it is")
    return meta


def store_rows(store: Path, meta: dict[str, Any], key: str) -> np.memmap:
    """Field ``key`` of the store, mapped read-only: (capacity, *shape)."""
    dtype, shape = meta["fields"][key]
    return np.memmap(store / f"{key}.bin", dtype=np.dtype(dtype), mode="r", shape=(int(meta["capacity"]), *shape))


def stored_episodes(row_episode: np.ndarray) -> list[tuple[int, int, int]]:
    """(episode id, first row, rows) of each maximal run of rows carrying the same episode id (0: never written),
    in row order. ``row_episode`` (R,) holds id + 1 per row, as the buffer's store writes it."""
    ids = np.asarray(row_episode)
    if not len(ids):
        return []
    edges = np.flatnonzero(np.diff(ids)) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [len(ids)]])
    return [(int(ids[s]) - 1, int(s), int(e - s)) for s, e in zip(starts, ends, strict=True) if ids[s] > 0]


def _digest(frames: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(frames).tobytes()).hexdigest()


class _Replayer:
    """One env of the run's task, settings and wrappers (the training env's), replaying episodes."""

    def __init__(self, saved: dict[str, Any]) -> None:
        from .config import Config
        from .envs import make_env

        cfg = Config.from_saved(saved)
        if cfg.obs != "rgb":
            raise CarryError(f"the run has obs={cfg.obs}: only obs=rgb buffers are carried without their frames")
        self.env, spec = make_env(cfg)
        if spec.domain != "dmcontrol":
            raise CarryError(f"task={cfg.task} is a {spec.domain} task: frames are re-rendered for DMControl only")
        self.channels = 3

    def first_frame(self, seed: int) -> np.ndarray:
        obs, _ = self.env.reset(seed=seed)
        return np.asarray(obs)[-self.channels:]

    def frames(self, seed: int, actions: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The newest frame of every row of an episode started with ``seed`` and stepped with ``actions``
        ((T, A): rows 1..T's actions): (T+1, 3, H, W) uint8, written into ``out`` when given."""
        first = self.first_frame(seed)
        if out is None:
            out = np.empty((len(actions) + 1, *first.shape), dtype=np.uint8)
        out[0] = first
        for t, a in enumerate(actions, start=1):
            obs = self.env.step(a)[0]
            out[t] = np.asarray(obs)[-self.channels:]
        return out

    def close(self) -> None:
        self.env.close()


def _run_settings(run: Path) -> dict[str, Any]:
    path = run / "config.json"
    if not path.is_file():
        raise CarryError(f"{run} has no config.json: give the folder of a training run")
    saved: dict[str, Any] = json.loads(path.read_text())
    return saved


def buffer_folders(run: Path) -> list[tuple[Path, int]]:
    """(buffer folder, rank) of a run folder: ``<run>/buffer`` and each data-parallel rank's
    ``<run>/rank<r>/buffer``."""
    out = [(run / "buffer", 0)] if (run / "buffer").is_dir() else []
    for d in sorted(run.glob("rank*/buffer")):
        rank = d.parent.name.removeprefix("rank")
        if rank.isdigit():
            out.append((d, int(rank)))
    return out


def _env_seeds(saved: dict[str, Any], rank: int) -> list[int]:
    from .distributed import rank_seed

    base = rank_seed(int(saved["seed"]), rank)
    return [base + i for i in range(int(saved.get("num_envs", 1)))]


def pack_store(store: Path, saved: dict[str, Any], rank: int = 0,
               progress: Callable[[str], None] | None = None) -> CarryReport:
    """Write ``store``'s ``frames.json`` (module docstring), replaying each episode not yet in it and checking its
    frames. Raises :class:`CarryError` when an episode's replay differs from its stored frames (the frames could
    then not be carried: keep ``obs.bin``)."""
    from .runs import reset_seed

    t0 = time.time()
    meta = _store_meta(store)
    if not (store / "obs.bin").is_file():
        raise CarryError(f"{store} has no obs.bin to pack (unpack it first: tdmpc2 buffer unpack)")
    obs, actions = store_rows(store, meta, "obs"), store_rows(store, meta, "action")
    row_episode = np.fromfile(store / "row_episode.bin", dtype=np.int64)
    old = read_frames_file(store)
    known = {(e["id"], e["start"], e["rows"]): e for e in old.get("episodes", [])} if old else {}
    env_seeds = _env_seeds(saved, rank)
    next_reset = [0] * len(env_seeds)  # per env: the reset count after the last matched episode
    episodes, not_carried, replayed = [], [], 0
    replayer: _Replayer | None = None
    try:
        for eid, start, n in sorted(stored_episodes(row_episode)):
            frames = np.asarray(obs[start:start + n])
            digest = _digest(frames)
            prior = known.get((eid, start, n))
            if prior is not None and prior["sha256"] == digest:
                episodes.append(prior)
                env, k = prior["env"], prior["reset"]
                next_reset[env] = max(next_reset[env], k + 1)
                continue
            if replayer is None:
                replayer = _Replayer(saved)
            # The reset that started it: the next expected reset of some env, or a few later.
            found = None
            for env, env_seed in enumerate(env_seeds):
                for k in range(next_reset[env], next_reset[env] + SEED_LOOKAHEAD):
                    if np.array_equal(replayer.first_frame(reset_seed(env_seed, k)), frames[0]):
                        found = (env, k)
                        break
                if found:
                    break
            if found is None:
                # Only an episode whose first rows a newer one overwrote (the buffer wrapped) has lost its reset
                # frame; any other that matches no reset seed means the frames do not come from these resets.
                before = int(row_episode[start - 1]) - 1 if start > 0 else -1
                if before <= eid:
                    raise CarryError(f"{store}: episode {eid} (rows {start}..{start + n - 1}) starts with a frame that "
                                     f"no reset of this run's envs (seeds {env_seeds}) renders: its frames cannot be "
                                     "re-rendered; keep obs.bin with this buffer")
                not_carried.append({"id": eid, "start": start, "rows": n})
                continue
            env, k = found
            seed = reset_seed(env_seeds[env], k)
            replay = replayer.frames(seed, np.asarray(actions[start + 1:start + n]))
            if not np.array_equal(replay, frames):
                bad = int(np.flatnonzero((replay != frames).reshape(n, -1).any(1))[0])
                raise CarryError(f"{store}: episode {eid} (rows {start}..{start + n - 1}) replayed from reset seed "
                                 f"{seed} differs from its stored frames from row {start + bad} on: this buffer's "
                                 "frames cannot be re-rendered from its actions; keep obs.bin with it")
            episodes.append({"id": eid, "start": start, "rows": n, "env": env, "reset": k, "seed": seed,
                             "sha256": digest})
            next_reset[env] = k + 1
            replayed += 1
            if progress is not None:
                progress(f"  episode {eid}: {n} frames replayed and equal")
    finally:
        if replayer is not None:
            replayer.close()
    doc = {
        "format": FORMAT,
        "about": "frames of this replay buffer, re-rendered from its actions by `tdmpc2 buffer unpack` (or a "
                 "resumed run) when obs.bin is missing",
        "task": saved.get("task"), "render": saved.get("render"), "env_seeds": env_seeds,
        "frame_shape": meta["fields"]["obs"][1], "episodes": episodes, "not_carried": not_carried,
    }
    tmp = store / (FRAMES_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, indent=0) + "\n")
    tmp.replace(store / FRAMES_FILE)
    return CarryReport(store, len(episodes), replayed, sum(e["rows"] for e in episodes), len(not_carried),
                       time.time() - t0)


def read_frames_file(store: Path) -> dict[str, Any] | None:
    path = store / FRAMES_FILE
    if not path.is_file():
        return None
    doc: dict[str, Any] = json.loads(path.read_text())
    if doc.get("format") != FORMAT:
        raise CarryError(f"{path} has format {doc.get('format')}; this version reads format {FORMAT}")
    return doc


def needs_unpack(store: Path) -> bool:
    """Whether ``store`` is a packed buffer without its frames (``frames.json`` there, ``obs.bin`` not)."""
    return (store / FRAMES_FILE).is_file() and not (store / "obs.bin").is_file()


def _render_episodes(store: Path, saved: dict[str, Any], episodes: list[dict[str, Any]]) -> tuple[int, str]:
    """Render ``episodes`` (entries of frames.json) into ``store``'s ``obs.bin.tmp`` rows (each process its own
    rows of the one file) and check their hashes: (episodes done, "" or the first mismatch's message)."""
    meta = _store_meta(store)
    actions = store_rows(store, meta, "action")
    dtype, shape = meta["fields"]["obs"]
    obs = np.memmap(store / "obs.bin.tmp", dtype=np.dtype(dtype), mode="r+", shape=(int(meta["capacity"]), *shape))
    replayer = _Replayer(saved)
    try:
        for i, e in enumerate(episodes):
            start, n = int(e["start"]), int(e["rows"])
            frames = replayer.frames(int(e["seed"]), np.asarray(actions[start + 1:start + n]), out=obs[start:start + n])
            if _digest(frames) != e["sha256"]:
                return i, (f"{store}: episode {e['id']} re-rendered from reset seed {e['seed']} does not match the "
                           "frames it was packed with (another renderer, MUJOCO_GL or MuJoCo build than the packing "
                           "machine's?); obs.bin was not written")
        obs.flush()
        return len(episodes), ""
    finally:
        replayer.close()
        del obs


def unpack_store(store: Path, saved: dict[str, Any], progress: Callable[[str], None] | None = None,
                 workers: int = 1) -> CarryReport:
    """Render ``store``'s ``obs.bin`` from its ``frames.json`` and stored actions, checking every episode's hash
    (:class:`CarryError` names the first that differs: another renderer or MuJoCo build). Rows of episodes that
    were not carried are marked unwritten, so a resumed run drops those episodes. ``workers`` > 1: that many
    processes render episodes side by side (each at the pixel env's stepping rate: about 20 frames/s with
    reference rendering on a CPU renderer)."""
    t0 = time.time()
    meta = _store_meta(store)
    doc = read_frames_file(store)
    if doc is None:
        raise CarryError(f"{store} has no {FRAMES_FILE}: it was not packed (tdmpc2 buffer pack)")
    if doc.get("task") != saved.get("task") or doc.get("render") != saved.get("render"):
        raise CarryError(f"{store}/{FRAMES_FILE} was packed for task={doc.get('task')} render={doc.get('render')}, "
                         f"the run is task={saved.get('task')} render={saved.get('render')}")
    tmp = store / "obs.bin.tmp"
    dtype, shape = meta["fields"]["obs"]
    # A sparse file of the store's size, rows written as their episodes are rendered.
    with open(tmp, "wb") as f:
        f.truncate(int(meta["capacity"]) * np.dtype(dtype).itemsize * int(np.prod(shape)))
    episodes = doc["episodes"]
    workers = max(1, min(workers, len(episodes)))
    try:
        if workers == 1:
            done, error = _render_episodes(store, saved, episodes)
        else:
            import concurrent.futures
            import multiprocessing

            # Interleaved shares, so that each process gets old (long) and new episodes alike.
            shares = [episodes[i::workers] for i in range(workers)]
            ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no inherited renderer or threads
            with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
                results = list(pool.map(_render_episodes, [store] * workers, [saved] * workers, shares))
            done = sum(d for d, _ in results)
            error = next((e for _, e in results if e), "")
        if error:
            raise CarryError(error)
        if progress is not None:
            progress(f"  {done} episodes re-rendered and checked")
    except BaseException:
        tmp.unlink(missing_ok=True)  # no half-rendered obs.bin is left to be taken for the real one
        raise
    if doc["not_carried"]:
        row_episode = np.memmap(store / "row_episode.bin", dtype=np.int64, mode="r+")
        for e in doc["not_carried"]:
            row_episode[int(e["start"]):int(e["start"]) + int(e["rows"])] = 0
        row_episode.flush()
    tmp.replace(store / "obs.bin")
    return CarryReport(store, len(episodes), len(episodes), sum(int(e["rows"]) for e in episodes),
                       len(doc["not_carried"]), time.time() - t0)


def pack(run: str | Path, progress: Callable[[str], None] | None = None) -> list[CarryReport]:
    """:func:`pack_store` for every buffer folder of run folder ``run``, holding the run folder while it works
    (a run training in it is refused)."""
    from .runs import RunLock

    run = Path(run)
    saved = _run_settings(run)
    folders = buffer_folders(run)
    if not folders:
        raise CarryError(f"{run} has no saved replay buffer (buffer/): it was trained with save_buffer=false")
    lock = RunLock(run)
    try:
        return [pack_store(store, saved, rank, progress) for store, rank in folders]
    finally:
        lock.release()


def unpack(run: str | Path, progress: Callable[[str], None] | None = None, workers: int = 1) -> list[CarryReport]:
    """:func:`unpack_store` (with ``workers`` processes) for every packed buffer folder of ``run`` that lacks its
    frames."""
    from .runs import RunLock

    run = Path(run)
    saved = _run_settings(run)
    lock = RunLock(run)
    try:
        return [unpack_store(store, saved, progress, workers) for store, _ in buffer_folders(run)
                if needs_unpack(store)]
    finally:
        lock.release()


def main(args: Sequence[str]) -> int:
    """``tdmpc2 buffer {pack,unpack} RUN_DIR``."""
    from .config import ConfigError

    usage = "use: tdmpc2 buffer pack RUN_DIR | tdmpc2 buffer unpack RUN_DIR [workers=N]"
    keys = dict(a.split("=", 1) for a in args[1:] if a.startswith("workers="))
    rest = [a for a in args if not a.startswith("workers=")]
    if len(rest) != 2 or rest[0] not in ("pack", "unpack") or (keys and rest[0] == "pack"):
        raise ConfigError(usage)
    sub, run = rest[0], rest[1].removeprefix("work_dir=")
    try:
        workers = int(keys.get("workers", os.cpu_count() or 1))
    except ValueError:
        raise ConfigError(f"workers={keys['workers']}: give a whole number of processes") from None
    if workers < 1:
        raise ConfigError(f"workers={workers}: give at least 1")

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    try:
        reports = pack(run, say) if sub == "pack" else unpack(run, say, workers)
    except CarryError as e:
        raise ConfigError(str(e)) from None
    if not reports:
        print(f"{run}: nothing to unpack (every buffer has its obs.bin)")
    for r in reports:
        print(r.summary("packed" if sub == "pack" else "unpacked"))
    if sub == "pack":
        print("obs.bin can now be left out when the run folder is copied or committed; a resumed run re-renders it")
    return 0
