"""Versioned, complete, atomically written checkpoints.

A checkpoint is one ``torch.save`` file holding::

    {"format": "tdmpc2", "version": 1, "config": {...}, "env_spec": {...},
     "agent": {"model", "optim", "pi_optim", "scale"}, "trainer": {step, episode, ...},
     "rng": {python, numpy, torch, cuda}, "buffer": {...} or None}

Files are written to a temporary file in the same folder, flushed to disk and renamed over the target, so a
crash at any moment leaves either the old or the new checkpoint, never a truncated one. The resume checkpoint is
written by :func:`save_rotating`, which keeps the one before as ``<name>.prev.pt``; :func:`load_latest` falls back
to it (with a warning) when the latest cannot be read. Official checkpoints of nicklashansen/tdmpc2
(``{"model": state_dict}``) are recognised and converted (see ``convert.py``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import random
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from .agent import TDMPC2
    from .buffer import ReplayBuffer
    from .config import Config

FORMAT = "tdmpc2"
VERSION = 1

ARCH_KEYS = (
    "obs", "num_enc_layers", "enc_dim", "num_channels", "mlp_dim", "latent_dim", "num_q", "num_bins",
    "simnorm_dim", "model_size", "task",
)


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used with the current configuration; the message says what differs."""


def _save_temp(obj: Any, path: Path) -> str:
    """torch.save ``obj`` to a fsynced temporary file next to ``path``; returns its name (removed on failure)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return tmp


def atomic_save(obj: Any, path: str | Path) -> None:
    """torch.save to ``path`` atomically (temp file + fsync + rename)."""
    path = Path(path)
    tmp = _save_temp(obj, path)
    try:
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def previous_path(path: str | Path) -> Path:
    """Where :func:`save_rotating` keeps the checkpoint before ``path``: ``checkpoint.pt`` -> ``checkpoint.prev.pt``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def _fsync_dir(folder: Path) -> None:
    """Make renames in ``folder`` durable (a no-op where directories cannot be opened, e.g. Windows)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def save_rotating(obj: Any, path: str | Path) -> None:
    """Write ``obj`` to ``path`` and keep the file it replaces as :func:`previous_path`, so the last two
    checkpoints survive. At every moment ``path`` is a complete checkpoint: the new file is written and fsynced
    as a temporary first (a failing write, e.g. a full disk, raises and leaves both old files as they were), the
    old one is hard-linked (copied where links are unsupported) to the previous name, then the new one is renamed
    over ``path``."""
    path = Path(path)
    tmp = _save_temp(obj, path)
    try:
        if path.is_file():
            prev = previous_path(path)
            fd2, prev_tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{prev.name}.", suffix=".tmp")
            os.close(fd2)
            try:
                os.unlink(prev_tmp)
                try:
                    os.link(path, prev_tmp)
                except OSError:
                    shutil.copyfile(path, prev_tmp)
                os.replace(prev_tmp, prev)
            except BaseException:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(prev_tmp)
                raise
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def checkpoint_exists(path: str | Path) -> bool:
    """A resume checkpoint at ``path``, or the previous one (a crash between the renames of
    :func:`save_rotating` cannot remove ``path``, but a user may have)."""
    return Path(path).is_file() or previous_path(path).is_file()


def load_latest(
    path: str | Path, required: tuple[str, ...] = ("agent", "trainer", "rng")
) -> tuple[dict[str, Any], Path, list[str]]:
    """The newest readable resume checkpoint: ``path``, else :func:`previous_path` (a corrupt or truncated latest
    file, e.g. from a disk that filled up outside our atomic writes). Returns the checkpoint, the file it came
    from and warnings to log. Raises CheckpointError when neither can be used."""
    path = Path(path)
    warnings: list[str] = []
    errors = []
    for candidate in (path, previous_path(path)):
        if not candidate.is_file():
            continue
        try:
            ckpt = load_file(candidate)
            missing = [k for k in required if k not in ckpt]
            if missing:
                raise CheckpointError(f"checkpoint {str(candidate)!r} lacks {', '.join(missing)}")
        except CheckpointError as e:
            errors.append(str(e))
            warnings.append(f"warning: {e}")
            continue
        if candidate != path:
            warnings.append(f"warning: resuming from the previous checkpoint {candidate} instead")
        return ckpt, candidate, warnings
    raise CheckpointError("no usable checkpoint to resume from: " + "; ".join(errors or [f"{path} does not exist"]))


def changed_settings(saved: dict[str, Any], cfg: Config, ignore: tuple[str, ...] = ("resume",)) -> list[str]:
    """``key: old -> new`` for every non-architecture key that differs between a checkpoint's config and ``cfg``
    (architecture keys are refused by :func:`check_compatible`); e.g. a longer ``steps`` or another
    ``eval_freq`` on resume, which is allowed and logged."""
    out = []
    for key, old in saved.items():
        if key in ARCH_KEYS or key in ignore or not hasattr(cfg, key):
            continue
        new = getattr(cfg, key)
        if old != new and not (isinstance(new, tuple) and list(new) == old):
            out.append(f"{key}: {old!r} -> {new!r}")
    return out


def atomic_write_text(text: str, path: str | Path) -> None:
    """Write a text file atomically (used for CSV logs that are rewritten)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def rng_state() -> dict[str, Any]:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def make_checkpoint(
    agent: TDMPC2, trainer_state: dict[str, Any], buffer: ReplayBuffer | None = None
) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "version": VERSION,
        "config": agent.cfg.to_dict(),
        "env_spec": dataclasses.asdict(agent.spec),
        "agent": agent.state_dict(),
        "trainer": trainer_state,
        "rng": rng_state(),
        "buffer": buffer.state_dict() if buffer is not None else None,
    }


def load_file(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint file (ours or an official one, converted) onto the CPU."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except (KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except BaseException as e:  # a truncated or foreign file (unpickling errors are of many types)
        raise CheckpointError(f"cannot read checkpoint {str(path)!r}: {e}") from e
    if isinstance(ckpt, dict) and ckpt.get("format") == FORMAT:
        if ckpt.get("version", 0) > VERSION:
            raise CheckpointError(
                f"checkpoint {path} has format version {ckpt['version']}; this tdmpc2 reads up to {VERSION}: upgrade"
            )
        return ckpt
    from .convert import convert_official

    return {"format": FORMAT, "version": VERSION, "agent": {"model": convert_official(ckpt)}, "official": True}


def _set_problem(saved: object, current: str) -> str | None:
    """The ``task`` difference between a checkpoint and the configuration; for two task sets, which tasks differ
    (None: the same task list, named two ways, e.g. set:<file> and its list)."""
    from . import tasks as T

    if isinstance(saved, str) and T.is_task_set(saved) and T.is_task_set(current):
        try:
            old, new = T.set_tasks(saved), T.set_tasks(current)
        except T.TaskSetError as e:
            return f"task: checkpoint {T.set_label(saved)}, current {T.set_label(current)} ({e})"
        if old == new:
            return None
        return f"task: another task set: {T.describe_set_difference(old, new, new_label='the current set')}"
    return f"task: checkpoint {saved!r}, current {current!r}"


def check_compatible(ckpt: dict[str, Any], cfg: Config, model: torch.nn.Module) -> None:
    """Raise CheckpointError listing config and tensor-shape differences between a checkpoint and a model."""
    problems = []
    saved_cfg = ckpt.get("config") or {}
    for key in ARCH_KEYS:
        if key in saved_cfg and saved_cfg[key] != getattr(cfg, key):
            problem = (_set_problem(saved_cfg[key], cfg.task) if key == "task" else
                       f"{key}: checkpoint {saved_cfg[key]!r}, current {getattr(cfg, key)!r}")
            if problem is not None:
                problems.append(problem)
    state = ckpt["agent"]["model"]
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)}, model {tuple(own[k].shape)}"
        for k in sorted(set(own) & set(state))
        if tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if missing:
        problems.append(f"missing in checkpoint: {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}")
    if unexpected:
        problems.append(f"not in model: {', '.join(unexpected[:8])}{' ...' if len(unexpected) > 8 else ''}")
    problems += shapes[:10]
    if problems:
        raise CheckpointError(
            "checkpoint does not match the current configuration:\n  - " + "\n  - ".join(problems)
            + "\nPass the task/model_size (and obs, episodic) the checkpoint was trained with."
        )
