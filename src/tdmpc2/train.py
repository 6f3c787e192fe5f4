"""``train(cfg)``: the entry point of ``tdmpc2 train``, which picks the trainer for ``cfg.task`` as the reference's
train.py does: online for single tasks (:class:`tdmpc2.trainer.OnlineTrainer`), offline from the dataset for the
task sets mt30/mt80 (:class:`tdmpc2.offline.OfflineTrainer`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from . import distributed
from .config import Config, changed_keys, with_run_settings
from .runs import TrainResult
from .stop import StopRequest
from .trainer import OnlineTrainer


def recorded_settings(run_dir: Path) -> dict[str, Any] | None:
    """The configuration a run in ``run_dir`` trained with: its resume checkpoint's (the one that matches the
    weights to be restored), else its config.json; None when there is no checkpoint to resume from (the run then
    starts afresh with the settings given) or neither records one."""
    from .checkpoint import checkpoint_exists, load_latest

    ckpt = run_dir / "models" / "checkpoint.pt"
    if not checkpoint_exists(ckpt):
        return None
    saved: Any = None
    try:
        saved = load_latest(ckpt)[0].get("config")
    except Exception:  # the trainer says what is wrong with the checkpoint when it resumes
        pass
    if not isinstance(saved, dict) or not saved:
        try:
            saved = json.loads((run_dir / "config.json").read_text())
        except (OSError, ValueError):
            return None
    return saved if isinstance(saved, dict) and saved else None


def keep_run_settings(cfg: Config, given: set[str]) -> Config:
    """``resume=true``: ``cfg`` with the run's own recorded learning settings (``config.RUN_KEYS``) where the
    command line (``given`` keys) did not set them, so that a resumed run continues as it started even after a
    default changed; the kept values that differ from this version's defaults are said on stderr."""
    saved = recorded_settings(cfg.run_dir) if cfg.resume else None
    if saved is None:
        return cfg
    cfg, kept = with_run_settings(cfg, saved, given)
    if kept and distributed.launched_rank() == 0:
        print("note: resuming with the run's own settings (not given on the command line): " + ", ".join(kept),
              file=sys.stderr, flush=True)
    return cfg


def train(cfg: Config, stop: StopRequest | None = None, given: set[str] | None = None) -> TrainResult:
    """Train an agent on ``cfg.task``: online for single tasks (:class:`OnlineTrainer`), offline from the dataset for
    the task sets mt30/mt80 (:class:`tdmpc2.offline.OfflineTrainer`), as the reference's train.py. SIGINT/SIGTERM
    already stop at a safe point while the trainer is being built (envs, a resumed checkpoint, the dataset).
    Started by ``torchrun --nproc_per_node=N``, the run is data-parallel over the N processes
    (:mod:`tdmpc2.distributed`). ``given``: the keys the command line set (``config.given_keys``); a resumed run
    keeps its own recorded learning settings for the others (:func:`keep_run_settings`). None: the keys whose
    values differ from the defaults for ``cfg``'s task and model size (:func:`tdmpc2.config.changed_keys`), so a
    run resumed from Python keeps its recorded settings too; a key set to its default value there counts as not
    given (pass ``given`` to say otherwise)."""
    if cfg.resume:  # only a resumed run has recorded settings to keep
        cfg = keep_run_settings(cfg, changed_keys(cfg) if given is None else given)
    stop = stop if stop is not None else StopRequest()
    with stop.handle_signals():
        # Under torchrun (WORLD_SIZE > 1): join the data-parallel run (tdmpc2.distributed); a stop is then agreed
        # by all ranks, so it is deferred before anything can request one.
        cfg, dist = distributed.init(cfg)
        if dist is not None:
            stop.defer(dist.any_rank, announce=dist.is_main)
        try:
            if cfg.multitask:
                from .offline import OfflineTrainer

                return OfflineTrainer(cfg, stop=stop).train()
            return OnlineTrainer(cfg, stop=stop).train()
        finally:
            if dist is not None:
                dist.close()


__all__ = ["keep_run_settings", "recorded_settings", "train"]
