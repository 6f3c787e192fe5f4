"""``train(cfg)``: the entry point of ``tdmpc2 train``, which picks the trainer for ``cfg.task`` as the reference's
train.py does: online for single tasks (:class:`tdmpc2.trainer.OnlineTrainer`), offline from the dataset for the
task sets mt30/mt80 (:class:`tdmpc2.offline.OfflineTrainer`)."""

from __future__ import annotations

from .config import Config
from .runs import TrainResult
from .stop import StopRequest
from .trainer import OnlineTrainer


def train(cfg: Config, stop: StopRequest | None = None) -> TrainResult:
    """Train an agent on ``cfg.task``: online for single tasks (:class:`OnlineTrainer`), offline from the dataset for
    the task sets mt30/mt80 (:class:`tdmpc2.offline.OfflineTrainer`), as the reference's train.py. SIGINT/SIGTERM
    already stop at a safe point while the trainer is being built (envs, a resumed checkpoint, the dataset)."""
    stop = stop if stop is not None else StopRequest()
    with stop.handle_signals():
        if cfg.multitask:
            from .offline import OfflineTrainer

            return OfflineTrainer(cfg, stop=stop).train()
        return OnlineTrainer(cfg, stop=stop).train()


__all__ = ["train"]
