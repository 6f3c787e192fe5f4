"""``train(cfg)``: the entry point of ``tdmpc2 train``, which picks the trainer for ``cfg.task`` as the reference's
train.py does: online for single tasks (:class:`tdmpc2.trainer.OnlineTrainer`), offline from the dataset for the
task sets mt30/mt80 (:class:`tdmpc2.offline.OfflineTrainer`)."""

from __future__ import annotations

from . import distributed
from .config import Config
from .runs import TrainResult
from .stop import StopRequest
from .trainer import OnlineTrainer


def train(cfg: Config, stop: StopRequest | None = None) -> TrainResult:
    """Train an agent on ``cfg.task``: online for single tasks (:class:`OnlineTrainer`), offline from the dataset for
    the task sets mt30/mt80 (:class:`tdmpc2.offline.OfflineTrainer`), as the reference's train.py. SIGINT/SIGTERM
    already stop at a safe point while the trainer is being built (envs, a resumed checkpoint, the dataset).
    Started by ``torchrun --nproc_per_node=N``, the run is data-parallel over the N processes
    (:mod:`tdmpc2.distributed`)."""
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


__all__ = ["train"]
