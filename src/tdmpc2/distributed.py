"""Data-parallel training with ``torch.distributed``: ``torchrun --nproc_per_node=N -m tdmpc2 train ...``.

Every process ("rank") holds a full copy of the agent and runs the ordinary training loop on its own data: its own
environments and replay buffer online, its own batches of the shared dataset offline. What ties the ranks together:

* **Gradients** are averaged over the ranks after every backward pass, one ``all_reduce`` of the flattened
  gradients per optimizer (:meth:`Dist.average_gradients`: divided by N, then summed, as DDP's default reducer
  does), before gradient clipping, so every rank clips the same averaged gradients with the same global norm and
  takes the same Adam step. We do not wrap the model in ``DistributedDataParallel``: the world-model loss calls five
  of the model's methods (and, for the TD targets, the policy without gradients) inside one ``torch.compile``\\ d
  function rather than one ``forward``, its graph leaves the policy's parameters without gradients (DDP would need
  ``find_unused_parameters`` and a module wrapper around a compiled bound method), and the two optimizers step
  different parameter sets at different points of one update. One explicit reduction per optimizer is the same
  arithmetic without those constraints, and leaves the single-process update untouched.
* **The running Q scale** (a 5th-95th percentile range over the batch) is computed from the Q values of all ranks
  (``all_gather``, :meth:`Dist.gather`), so it is the same on every rank and equals what one process holding the
  whole batch computes; averaging per-rank scales would not be.
* **Parameters** are broadcast from rank 0 when training starts (:meth:`Dist.broadcast_agent`); a resumed run loads
  rank 0's checkpoint on every rank first.
* **Stopping**: a signal only marks a stop *pending* on the rank that got it; the ranks agree on it at the loops'
  safe points (:meth:`Dist.any_rank`, one tiny ``all_reduce`` per agent step, offline iteration and update), so
  they all stop after the same update.

Collectives time out after ``dist_timeout`` seconds (``init_process_group(timeout=...)``): a rank that stopped
answering ends the job with :class:`DistributedError` naming the rank and the timeout instead of a hang. A rank that
*dies* is noticed sooner: gloo reports the closed connection at the next collective, and torchrun itself stops the
other ranks (SIGTERM, then SIGKILL after its ``--shutdown_timeout``) and exits non-zero naming the failed rank.
Waiting for rank 0's evaluation uses a group of its own without a practical time limit (an evaluation can take
longer than any timeout sized for a training step).

Devices: gloo on the CPU; NCCL with ``device=auto``/``cuda`` where CUDA is available, rank ``r`` on
``cuda:LOCAL_RANK``. Small control messages (stop flags, evaluation results) always go through gloo on the host.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable, Iterable
from datetime import timedelta
from typing import TYPE_CHECKING, Any

import torch
import torch.distributed as dist

from .config import Config, ConfigError

if TYPE_CHECKING:
    from .agent import TDMPC2
    from .stop import StopRequest

#: Rank r seeds its environments, replay-buffer sampler and torch/NumPy RNGs with ``seed + RANK_SEED_STRIDE * r``
#: (rank 0: exactly the single-process seeds; env i of rank r: ``seed + RANK_SEED_STRIDE * r + i``).
RANK_SEED_STRIDE = 10_000

#: Elements per gradient all_reduce (a flat float32 buffer of at most 64 MiB at a time, like DDP's buckets).
BUCKET_ELEMENTS = 1 << 24

#: How long the other ranks wait for rank 0's evaluation (its own group, see the module docstring).
EVAL_WAIT = timedelta(days=7)


class DistributedError(RuntimeError):
    """A collective of a data-parallel run failed: another rank died or did not answer within ``dist_timeout``."""


def launched_world_size() -> int:
    """The number of processes the launcher started (torchrun sets WORLD_SIZE); 1 without a launcher."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        raise ConfigError(f"WORLD_SIZE={os.environ['WORLD_SIZE']!r} is not an integer") from None


def launched_rank() -> int:
    """This process's rank as the launcher set it (RANK); 0 without a launcher."""
    return int(os.environ.get("RANK", "0") or 0)


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s environments, sampler and RNGs (rank 0: ``seed`` itself)."""
    return seed + RANK_SEED_STRIDE * rank


class Dist:
    """This process's place in a data-parallel run and the collectives the trainers and the agent use.

    Args:
        rank, world_size, local_rank: as set by the launcher (RANK, WORLD_SIZE, LOCAL_RANK).
        device: this rank's device (``cuda:LOCAL_RANK`` with NCCL, else the CPU).
        timeout: ``dist_timeout`` in seconds (for the error messages; the groups carry it).
    """

    def __init__(self, rank: int, world_size: int, local_rank: int, device: torch.device, timeout: float,
                 control: Any, eval_wait: Any) -> None:
        self.rank, self.world_size, self.local_rank = rank, world_size, local_rank
        self.device = device
        self.timeout = timeout
        self._control = control  # gloo group for host-side flags
        self._eval_wait = eval_wait  # gloo group without a practical timeout (rank 0 evaluating)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def _failed(self, what: str, e: BaseException) -> DistributedError:
        return DistributedError(
            f"rank {self.rank} of {self.world_size}: {what} failed: another process of the job ended or did not "
            f"answer within dist_timeout={self.timeout:g} s (see the launcher's summary for which rank failed "
            f"first): {str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}")

    # -- the update ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def average_gradients(self, params: Iterable[torch.Tensor]) -> None:
        """Replace the gradients of ``params`` (those that have one; the same on every rank) by their mean over
        the ranks: flattened into buckets of at most :data:`BUCKET_ELEMENTS`, divided by N, all_reduce-summed."""
        grads = [p.grad for p in params if p.grad is not None]
        bucket: list[torch.Tensor] = []
        size = 0
        for g in grads:
            if bucket and size + g.numel() > BUCKET_ELEMENTS:
                self._reduce_bucket(bucket)
                bucket, size = [], 0
            bucket.append(g)
            size += g.numel()
        if bucket:
            self._reduce_bucket(bucket)

    def _reduce_bucket(self, grads: list[torch.Tensor]) -> None:
        flat = torch.cat([g.reshape(-1) for g in grads])
        flat.div_(self.world_size)
        try:
            dist.all_reduce(flat)
        except RuntimeError as e:
            raise self._failed("averaging the gradients", e) from e
        offset = 0
        for g in grads:
            n = g.numel()
            g.copy_(flat[offset:offset + n].view_as(g))
            offset += n

    def gather(self, x: torch.Tensor) -> torch.Tensor:
        """The ranks' ``x`` (B, ...) concatenated along dim 0 in rank order: (N * B, ...), on every rank."""
        x = x.contiguous()
        parts = [torch.empty_like(x) for _ in range(self.world_size)]
        try:
            dist.all_gather(parts, x)
        except RuntimeError as e:
            raise self._failed("gathering the Q values for the running scale", e) from e
        return torch.cat(parts)

    @torch.no_grad()
    def broadcast_agent(self, agent: TDMPC2) -> None:
        """Rank 0's weights (parameters and buffers: target Qs included) and running scale on every rank."""
        tensors = [*agent.model.state_dict().values(), agent.scale.value]
        try:
            for t in tensors:
                dist.broadcast(t, src=0)
        except RuntimeError as e:
            raise self._failed("broadcasting rank 0's weights", e) from e

    # -- control ---------------------------------------------------------------------------------------------
    def any_rank(self, flag: bool, what: str = "agreeing on a stop") -> bool:
        """True on every rank if ``flag`` is true on any rank (one all_reduce of one int over gloo): a pending
        stop (:meth:`tdmpc2.stop.StopRequest.agree`), a replay buffer that cannot be sampled yet."""
        t = torch.tensor([int(flag)])
        try:
            dist.all_reduce(t, op=dist.ReduceOp.MAX, group=self._control)
        except RuntimeError as e:
            raise self._failed(what, e) from e
        return bool(t.item())

    def from_main(self, obj: Any, waiting: bool = False) -> Any:
        """Rank 0's ``obj`` (picklable) on every rank. ``waiting``: the other ranks wait here while rank 0
        evaluates (the group without a practical timeout)."""
        group = self._eval_wait if waiting else self._control
        if self.rank == 0:
            data = torch.frombuffer(bytearray(pickle.dumps(obj)), dtype=torch.uint8)
            size = torch.tensor([data.numel()], dtype=torch.long)
        else:
            size = torch.zeros(1, dtype=torch.long)
        try:
            dist.broadcast(size, src=0, group=group)
            if self.rank != 0:
                data = torch.empty(int(size.item()), dtype=torch.uint8)
            dist.broadcast(data, src=0, group=group)
        except RuntimeError as e:
            raise self._failed("waiting for rank 0's evaluation" if waiting else "receiving rank 0's state", e) from e
        return obj if self.rank == 0 else pickle.loads(data.numpy().tobytes())

    def evaluate_on_main(self, evaluate: Callable[[StopRequest], bool], evals: list[dict[str, Any]],
                         stop: StopRequest) -> bool:
        """A trainer's evaluation in a data-parallel run: rank 0 runs ``evaluate(stop.local())`` (which appends its
        row to ``evals`` and returns False when a stop cut it short) while the others wait; every rank then records
        rank 0's row, and a stop that cut the evaluation short is agreed by all ranks."""
        before = len(evals)
        done = evaluate(stop.local()) if self.rank == 0 else None
        done, row = self.from_main((done, evals[-1] if len(evals) > before else None), waiting=True)
        if self.rank != 0 and row is not None:
            evals.append(row)
        if not done:
            stop.agree()  # rank 0 has a stop pending: now every rank stops
        return bool(done)

    def close(self) -> None:
        """Leave the process group (the end of the run)."""
        global _ACTIVE
        if _ACTIVE is self:
            _ACTIVE = None
        if dist.is_initialized():
            dist.destroy_process_group()


_ACTIVE: Dist | None = None


def current() -> Dist | None:
    """The data-parallel run this process takes part in (set by :func:`init`), or None."""
    return _ACTIVE


def init(cfg: Config) -> tuple[Config, Dist | None]:
    """Join the data-parallel run started by torchrun (WORLD_SIZE > 1), else do nothing (returns ``cfg``, None).

    Picks the backend from the device (NCCL for CUDA, rank r on ``cuda:LOCAL_RANK``; gloo on the CPU) and returns
    ``cfg`` with that device, so every rank's trainer builds its agent there.
    """
    global _ACTIVE
    world = launched_world_size()
    if world <= 1:
        return cfg, None
    if _ACTIVE is not None:
        return cfg.replace(device=str(_ACTIVE.device)), _ACTIVE
    missing = [k for k in ("RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise ConfigError(f"WORLD_SIZE={world} but {', '.join(missing)} are not set: start several processes with "
                          "torchrun --nproc_per_node=N -m tdmpc2 train ...")
    rank = launched_rank()
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    if cfg.num_envs >= RANK_SEED_STRIDE:
        raise ConfigError(f"num_envs={cfg.num_envs}: with several processes at most {RANK_SEED_STRIDE - 1} envs per "
                          "process (their seeds would overlap the next rank's)")
    name = cfg.device
    if name in ("auto", "cuda") and torch.cuda.is_available():
        if torch.cuda.device_count() <= local_rank:
            raise ConfigError(f"LOCAL_RANK={local_rank} but this machine has {torch.cuda.device_count()} GPUs: "
                              "start at most one process per GPU (--nproc_per_node)")
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
        backend = "nccl"
    elif name in ("auto", "cpu"):
        device, backend = torch.device("cpu"), "gloo"
    elif name == "cuda":
        raise ConfigError("device=cuda was requested but CUDA is not available; use device=auto or device=cpu")
    else:
        raise ConfigError(f"device={name} with several processes: each rank picks its own device; use device=auto, "
                          "cuda (rank r on cuda:LOCAL_RANK) or cpu")
    timeout = timedelta(seconds=cfg.dist_timeout)
    dist.init_process_group(backend, timeout=timeout, rank=rank, world_size=world)
    control = dist.new_group(backend="gloo", timeout=timeout)
    eval_wait = dist.new_group(backend="gloo", timeout=EVAL_WAIT)
    _ACTIVE = Dist(rank, world, local_rank, device, cfg.dist_timeout, control, eval_wait)
    return cfg.replace(device=str(device)), _ACTIVE


__all__ = ["RANK_SEED_STRIDE", "Dist", "DistributedError", "current", "init", "launched_rank",
           "launched_world_size", "rank_seed"]
