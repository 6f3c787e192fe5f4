"""What the online and offline trainers share about a run: its result (:class:`TrainResult`), seeding
(:func:`set_seed`, :func:`reset_seed`), the observation-to-tensor conversion, the non-finite checks
(:class:`NonFiniteError`, :func:`nonfinite_parts`), the running sums of update metrics (:class:`MetricSums`) and
the hold of a run folder by one process (:class:`RunLock`)."""

from __future__ import annotations

import datetime
import math
import os
import random
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
import torch

from .agent import TDMPC2
from .config import ConfigError


def set_seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)


def to_tensor(obs: np.ndarray) -> torch.Tensor:
    t = torch.from_numpy(np.asarray(obs))
    return t if t.dtype == torch.uint8 else t.float()


@dataclass
class TrainResult:
    """What a finished (or interrupted) run reached."""

    agent: TDMPC2
    step: int  # agent steps taken
    num_updates: int
    episodes: int
    evals: list[dict] = field(default_factory=list)
    run_dir: Path | None = None
    interrupted: bool = False  # stopped by a signal (or StopRequest.request) before the end
    forced: bool = False  # stopped at once by a second signal: nothing was saved at that moment


class RunInUseError(ConfigError):
    """A second training process was started on a run folder that one is training in."""


class RunLock:
    """One training process's hold of its run folder, so that a second ``tdmpc2 train`` on the same folder (the
    same command in another terminal, a scheduler's requeue while the first job still runs) stops at once, naming
    the holder, instead of both appending to its logs, replay buffer and checkpoints.

    An OS file lock (``flock``) on ``<folder>/.lock``: the OS releases it when the process ends, however it ends,
    so a killed run leaves nothing stale to clean up. Where the platform or file system has no ``flock``
    (Windows, some network mounts), no lock is taken. The file holds the holder's pid, host and start time, for
    the message."""

    NAME = ".lock"

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._file: IO[str] | None = None
        self.acquire()

    def acquire(self) -> None:
        """Take the folder (done by the constructor; again after :meth:`release`, e.g. a trainer whose ``train()``
        is called a second time). Raises :class:`RunInUseError` when another process or object holds it."""
        if self._file is not None:
            return
        try:
            import fcntl
        except ImportError:  # no flock here
            return
        folder = self.folder
        folder.mkdir(parents=True, exist_ok=True)
        f = open(folder / self.NAME, "a+")  # held open: the lock lives as long as the file
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:  # held by another open file: another process (or trainer) is in this folder
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise RunInUseError(f"{folder} is in use: {holder} is training in it. Wait for it or stop it (Ctrl-C, "
                                "SIGTERM: it checkpoints), then rerun with resume=true; or give this run another "
                                "work_dir / exp_name") from None
        except OSError:  # a file system without locks (some network mounts): go on unguarded, as without flock
            f.close()
            return
        f.seek(0)
        f.truncate()
        since = datetime.datetime.now().isoformat(timespec="seconds")
        f.write(f"pid {os.getpid()} on {socket.gethostname()} since {since}\n")
        f.flush()
        self._file = f

    def release(self) -> None:
        """Give the folder up (closing the file releases the lock); idempotent."""
        if self._file is not None:
            self._file.close()
            self._file = None

    @property
    def held(self) -> bool:
        return self._file is not None


class NonFiniteError(RuntimeError):
    """A NaN or infinity from an environment (observation, reward, action) or in an update (loss, gradient)."""


def eval_seed(seed: int, step: int) -> int:
    """Seed of the evaluation at ``step`` of a run seeded ``seed`` (its episode e starts from seed + e): each
    evaluation starts from new initial states, as the reference's, whose env RNG runs on, while a resumed run
    evaluates on the same ones as an uninterrupted run."""
    return int(np.random.SeedSequence([seed, 1_000_003, step]).generate_state(1)[0]) % 2**31


def reset_seed(env_seed: int, k: int) -> int:
    """Seed of the ``k``-th reset (0-based) of the training env built with ``env_seed``. The first is
    ``env_seed`` itself (as before); every later one is derived from (env_seed, k) rather than continuing the env's
    RNG, so a resumed run resets its envs exactly as an uninterrupted run does."""
    if k == 0:
        return env_seed
    return int(np.random.SeedSequence([env_seed, k]).generate_state(1)[0])


def nonfinite_parts(obs, reward=0.0) -> list[str]:
    """Which of an env step's observation and reward are not finite (NumPy on the host: no device sync)."""
    bad = []
    o = np.asarray(obs)
    if o.dtype.kind in "fc" and not np.isfinite(o).all():
        bad.append("observation")
    if not math.isfinite(float(reward)):
        bad.append("reward")
    return bad


class MetricSums:
    """Running sums of the update metrics since the last log row, kept on the device (no host sync per update).

    The trainers used to keep every update's metric dict until the row was written. With the compiled fused-kernel
    update, each retained dict kept about 2 MB of host memory alive (measured: 2.3 MB per update at model_size=1,
    0.1 MB without the fused kernels, nothing with running sums), so the ``seed_steps`` pretraining updates of one
    episode grew a model_size=1 run to 6.7 GB. Summing as they arrive lets each update's outputs go at once."""

    def __init__(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.count = 0

    def append(self, metrics: dict[str, torch.Tensor]) -> None:
        if not self.sums:
            self.sums = {k: v.detach().float().clone() for k, v in metrics.items()}
        else:
            for k, v in metrics.items():
                self.sums[k] = self.sums[k] + v.detach().float()
        self.count += 1

    def clear(self) -> None:
        self.sums, self.count = {}, 0

    def __len__(self) -> int:
        return self.count

    def means(self) -> dict[str, float]:
        """Mean of each metric; one host sync for all of them (stacked on the device, then read back)."""
        if not self.count:
            return {}
        keys = list(self.sums)
        values = (torch.stack([self.sums[k] for k in keys]) / self.count).tolist()
        return dict(zip(keys, values, strict=True))


def _metric_means(metrics: MetricSums) -> dict[str, float]:
    return metrics.means()


__all__ = ["MetricSums", "NonFiniteError", "TrainResult", "nonfinite_parts", "reset_seed", "set_seed", "to_tensor"]
