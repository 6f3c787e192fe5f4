"""N environments of one task, stepped together for vectorized collection (``num_envs=N``).

Environment ``i`` is built by :func:`~tdmpc2.envs.make_env` with seed ``cfg.seed + i`` and its action space is
seeded with the same number, so env ``i`` of a vectorized run sees exactly what the single env of a run with
``seed=cfg.seed + i`` sees (same initial states, same random seed-phase actions).

Unlike ``gymnasium.vector``, nothing resets automatically: the trainer resets each env itself when that env's
episode has ended (with its own seed on the first reset), because it stores every env's episode separately and
needs the final observation of each episode and the ``terminated``/``truncated`` flags kept apart.

Backends (``vector_backend``):
    sync:  the N envs in this process, stepped one after another. No overhead; the right choice for fast
        simulators (DMControl state tasks), where one batched planning call is what vectorization buys.
    async: one worker process per env, stepped in parallel; for slow simulators (pixels, ManiSkill, MyoSuite)
        on machines with spare CPU cores. Workers are started with ``spawn``: a forked child inherits the parent's
        OpenGL/EGL (and CUDA) state and can hang on its first render, so each worker is a fresh interpreter
        (which imports tdmpc2, hence torch, once). An env registered with :func:`tdmpc2.envs.register` is
        registered again in each worker, so its factory must be picklable (a module-level function or class).
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import signal
import traceback
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, SupportsFloat

import numpy as np

from .spec import EnvSpec

if TYPE_CHECKING:
    import gymnasium as gym

    from ..config import Config

#: What ``step`` returns per env: (obs, reward, terminated, truncated, info), as ``gymnasium.Env.step``.
StepResult = tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]


class VectorEnv:
    """Interface of the N-env collections; see :class:`SyncVectorEnv` and :class:`AsyncVectorEnv`."""

    num_envs: int
    spec: EnvSpec

    def reset(self, indices: Sequence[int], seeds: Sequence[int | None]) -> list[np.ndarray]:
        """Reset envs ``indices`` (``seeds[k]`` for ``indices[k]``; None continues the env's RNG).
        Returns their first observations, each of shape ``spec.obs_shape``."""
        raise NotImplementedError

    def sample_actions(self) -> list[np.ndarray]:
        """One random action (A,) per env, each from that env's own (seeded) action space."""
        raise NotImplementedError

    def step(self, actions: Sequence[np.ndarray]) -> list[StepResult]:
        """Step every env with its action ``actions[i]`` (A,) in [-1, 1]; one result per env, in order."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class SyncVectorEnv(VectorEnv):
    """The N envs in this process. With N = 1 the calls are exactly those of a plain single-env loop."""

    def __init__(self, envs: list[gym.Env], spec: EnvSpec) -> None:
        self.envs = envs
        self.num_envs = len(envs)
        self.spec = spec

    def reset(self, indices: Sequence[int], seeds: Sequence[int | None]) -> list[np.ndarray]:
        return [self.envs[i].reset(seed=s)[0] for i, s in zip(indices, seeds, strict=True)]

    def sample_actions(self) -> list[np.ndarray]:
        return [env.action_space.sample() for env in self.envs]

    def step(self, actions: Sequence[np.ndarray]) -> list[StepResult]:
        return [env.step(a) for env, a in zip(self.envs, actions, strict=True)]

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _send_error(conn, error: BaseException) -> None:
    """Send an exception (with its traceback text) to the trainer; unpicklable ones as a RuntimeError."""
    tb = traceback.format_exc()
    try:
        conn.send(("error", (error, tb)))
    except Exception:  # the exception object itself does not pickle
        conn.send(("error", (RuntimeError(f"{type(error).__name__}: {error}"), tb)))


def _worker(conn, cfg: Config, seed: int, custom: tuple | None) -> None:
    """Body of one async worker: build the env, then serve (command, argument) requests until "close".
    ``custom``: the registry entry of ``cfg.task`` when it is a registered custom env (a fresh interpreter does
    not have it)."""
    # Ctrl-C reaches the whole process group; the trainer handles it (checkpoint) and then closes its workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from . import make_env, registry

    try:
        if custom is not None:
            registry.CUSTOM[cfg.task] = custom
        env, spec = make_env(cfg, seed=seed)
        env.action_space.seed(seed)
    except BaseException as e:  # every failure goes back to the trainer, which re-raises it
        _send_error(conn, e)
        conn.close()
        return
    conn.send(("ok", spec))
    while True:
        try:
            cmd, arg = conn.recv()
        except EOFError:  # the trainer went away
            break
        try:
            if cmd == "step":
                obs, reward, terminated, truncated, info = env.step(arg)
                out: Any = (obs, reward, bool(terminated), bool(truncated), info)
            elif cmd == "reset":
                out = env.reset(seed=arg)[0]
            elif cmd == "sample":
                out = env.action_space.sample()
            elif cmd == "close":
                env.close()
                conn.send(("ok", None))
                break
            else:
                raise ValueError(f"unknown command {cmd!r}")
        except Exception as e:  # reported to the trainer, which re-raises it
            _send_error(conn, e)
            continue
        conn.send(("ok", out))
    conn.close()


def _raise_from_worker(index: int, payload: tuple[BaseException, str]) -> None:
    """Re-raise a worker's exception as itself (so e.g. an unknown task stays an UnknownTaskError), with the
    worker's traceback as a note."""
    error, tb = payload
    error.add_note(f"raised in environment worker {index}:\n{tb}")
    raise error


class AsyncVectorEnv(VectorEnv):
    """One worker process per env, stepped in parallel: all requests are sent, then all replies received.

    Args:
        cfg: the run's configuration (each worker calls ``make_env(cfg, seed=seeds[i])``).
        seeds: one seed per env.
    """

    def __init__(self, cfg: Config, seeds: Sequence[int]) -> None:
        from .registry import CUSTOM

        ctx = mp.get_context("spawn")  # not fork: see the module docstring
        custom = CUSTOM.get(cfg.task)
        self.num_envs = len(seeds)
        self._conns, self._procs = [], []
        self._closed = False
        try:
            for seed in seeds:
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, args=(child, cfg, int(seed), custom), daemon=True)
                self._conns.append(parent)
                try:
                    proc.start()
                except (pickle.PicklingError, AttributeError, TypeError) as e:
                    raise ValueError(
                        f"vector_backend=async starts each env in a new process, which needs the factory of task "
                        f"{cfg.task!r} to be picklable (a module-level function or class, not a lambda or a local "
                        f"function): {e}. Register such a factory, or use vector_backend=sync"
                    ) from e
                finally:
                    child.close()
                self._procs.append(proc)
            specs = self._gather()
        except BaseException:
            self.close()
            raise
        self.spec = specs[0]

    def _gather(self, conns: Sequence | None = None) -> list[Any]:
        """Receive one reply from each of ``conns`` (default: all), raising the first worker error."""
        conns = self._conns if conns is None else conns
        replies = []
        for conn in conns:
            try:
                replies.append(conn.recv())
            except EOFError:
                replies.append(("error", (EOFError("worker exited"), "the worker process exited unexpectedly")))
        for conn, (status, payload) in zip(conns, replies, strict=True):
            if status != "ok":
                _raise_from_worker(self._conns.index(conn), payload)
        return [payload for _, payload in replies]

    def reset(self, indices: Sequence[int], seeds: Sequence[int | None]) -> list[np.ndarray]:
        conns = [self._conns[i] for i in indices]
        for conn, seed in zip(conns, seeds, strict=True):
            conn.send(("reset", seed))
        return self._gather(conns)

    def sample_actions(self) -> list[np.ndarray]:
        for conn in self._conns:
            conn.send(("sample", None))
        return self._gather()

    def step(self, actions: Sequence[np.ndarray]) -> list[StepResult]:
        for conn, action in zip(self._conns, actions, strict=True):
            conn.send(("step", np.asarray(action)))
        return self._gather()

    def close(self) -> None:
        """Stop the workers (also after an interrupt, when replies may still be in flight: none is awaited)."""
        if self._closed:
            return
        self._closed = True
        for conn in self._conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=1)
        for conn in self._conns:
            conn.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            self.close()


def make_vector_env(cfg: Config, num_envs: int | None = None, backend: str | None = None) -> VectorEnv:
    """Build ``num_envs`` (default ``cfg.num_envs``) envs of ``cfg.task``; env ``i`` gets seed ``cfg.seed + i``.

    ``backend`` (default ``cfg.vector_backend``): "sync" (in-process) or "async" (one worker process per env).
    The envs' common :class:`EnvSpec` is ``.spec`` of the result.
    """
    from . import make_env

    n = cfg.num_envs if num_envs is None else num_envs
    backend = cfg.vector_backend if backend is None else backend
    seeds = [cfg.seed + i for i in range(n)]
    if backend == "async":
        return AsyncVectorEnv(cfg, seeds)
    if backend != "sync":
        raise ValueError(f"vector_backend={backend!r}: choose sync or async")
    envs, spec = [], None
    for seed in seeds:
        env, spec_i = make_env(cfg, seed=seed)
        env.action_space.seed(seed)
        envs.append(env)
        spec = spec or spec_i
    assert spec is not None
    return SyncVectorEnv(envs, spec)


__all__ = ["AsyncVectorEnv", "StepResult", "SyncVectorEnv", "VectorEnv", "make_vector_env"]
