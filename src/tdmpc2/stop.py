"""Stopping a run is an event, not an exception.

SIGINT (Ctrl-C) and SIGTERM (what ``timeout`` and job schedulers send) only set a flag on a :class:`StopRequest`;
the loops check it at their safe points (after an agent step, an update, an offline iteration; an evaluation is
abandoned at its next agent step and runs again on resume), write a consistent checkpoint and return normally.
Raising from the signal handler, as before, threw the exception into whatever ran at that moment: half an update
(world-model step applied, policy step not), or a compiled graph calling our C++ kernels, where it surfaced as an
unrelated ``RuntimeError`` from inductor's shims.

A second SIGINT/SIGTERM while a stop is pending stops at once: the handler raises ``KeyboardInterrupt`` (nothing
is saved then; the last checkpoint stays as it was).

In a data-parallel run (:mod:`tdmpc2.distributed`) the ranks must stop after the same update: there a signal only
makes a stop *pending* on the rank that got it (:meth:`StopRequest.defer`), and the loops call :meth:`agree` at
their safe points, where the ranks exchange their pending flags and all of them stop together. A repeated signal
within :data:`REPEAT_WINDOW` seconds of the first is the same stop there (Ctrl-C reaches every rank from the
terminal and again from torchrun, which forwards it).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: Seconds after a first signal in which another one does not count as a second (deferred, data-parallel runs).
REPEAT_WINDOW = 3.0


class StopRequest:
    """A flag shared by a run's loops. ``bool(stop)`` is True once a stop was requested (by a signal while
    :meth:`handle_signals` is active, or by :meth:`request`)."""

    def __init__(self) -> None:
        self.reason: str | None = None  # "SIGINT", "SIGTERM" or the reason given to request()
        self.count = 0  # signals received while handling them
        self._exit_message: str | None = None  # set by nothing_to_save()
        # Data-parallel runs (defer()): requests wait here until the ranks agree on them at a safe point.
        self._agree: Callable[[bool], bool] | None = None
        self.pending: str | None = None
        self._first_signal = 0.0
        self.announce = True  # say on stderr that a signal was received (off on the ranks other than 0)

    def __bool__(self) -> bool:
        return self.reason is not None

    def defer(self, agree: Callable[[bool], bool], announce: bool = True) -> None:
        """From now on a request (or signal) is only pending until :meth:`agree`, which calls ``agree(pending)``
        (True when any rank has one pending; the same on every rank) at a safe point of the loop."""
        self._agree = agree
        self.announce = announce
        if self.reason is not None and self.pending is None:
            self.pending, self.reason = self.reason, None

    def agree(self) -> bool:
        """``bool(self)`` at a safe point. In a deferred (data-parallel) run every rank calls it at the same
        points; a stop pending on any rank becomes a stop on all of them (reason: this rank's, or
        "stop on another rank")."""
        if self._agree is not None and self.reason is None and self._agree(self.pending is not None):
            self.reason = self.pending or "stop on another rank"
        return self.reason is not None

    def local(self) -> StopRequest:
        """A view whose truth is this process's own request, pending or agreed: for code that runs on one rank
        only (rank 0's evaluation), which may give up early without the others."""
        view = _LocalStop()
        view.source = self
        return view

    @property
    def forced(self) -> bool:
        """A second signal arrived: the run was stopped at once, not at a safe point."""
        return self.count >= 2

    def request(self, reason: str = "request") -> None:
        """Ask the loop to stop at its next safe point (what the signal handler does; also usable from code)."""
        if self._agree is not None:
            if self.pending is None:
                self.pending = reason
        elif self.reason is None:
            self.reason = reason

    def _handler(self, signum: int, frame) -> None:
        if self._agree is not None and self.count and time.monotonic() - self._first_signal < REPEAT_WINDOW:
            return  # the same stop, delivered twice (terminal and launcher)
        self.count += 1
        if self.count == 1:
            self._first_signal = time.monotonic()
        self.request(signal.Signals(signum).name)
        reason = self.reason or self.pending
        if self._exit_message is not None:
            # The run's state is its last checkpoint (or nothing yet): exit now instead of waiting for the code
            # running, typically a compile that may take minutes, to reach a safe point. Logs are flushed row by row.
            with contextlib.suppress(OSError):
                os.write(2, f"\nstopped ({reason}) {self._exit_message}\n".encode())
            os._exit(0)
        if self.count >= 2:
            raise KeyboardInterrupt
        if not self.announce:
            return
        # os.write, not print: a handler that prints can re-enter a half-written buffered stream.
        with contextlib.suppress(OSError):
            os.write(2, f"\n{reason}: stopping at the next safe point (a checkpoint is written); "
                        "send it again to stop at once\n".encode())

    @contextlib.contextmanager
    def nothing_to_save(self, message: str) -> Iterator[None]:
        """Within this block (while :meth:`handle_signals` is active) a signal ends the process at once with exit
        code 0, after printing ``stopped (<signal>) <message>``. For stretches that change nothing a checkpoint
        would keep, such as compiling before a loop starts. A stop requested before the block (or by
        :meth:`request`) is left to the loop's safe points."""
        self._exit_message = message
        try:
            yield
        finally:
            self._exit_message = None

    @contextlib.contextmanager
    def handle_signals(self) -> Iterator[StopRequest]:
        """Route SIGINT and SIGTERM to this request while the block runs; the previous handlers come back after.
        Outside the main thread (where Python cannot install handlers) this does nothing."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous = {s: signal.getsignal(s) for s in SIGNALS}
        for s in SIGNALS:
            signal.signal(s, self._handler)
        try:
            yield self
        finally:
            for s, h in previous.items():
                signal.signal(s, h)


class _LocalStop(StopRequest):
    """:meth:`StopRequest.local`: true once its source has a stop requested here, pending or agreed."""

    source: StopRequest

    def __bool__(self) -> bool:
        return bool(self.source) or self.source.pending is not None


def run_child(cmd: list[str]) -> tuple[int, str | None]:
    """Run ``cmd`` (a ``tdmpc2`` command, e.g. one run of a benchmark script) and wait for it, passing stops on.

    SIGINT and SIGTERM sent to this process are forwarded to the child, one for one, and this process waits
    while the child stops at its safe point and checkpoints. The child runs in its own process group, so Ctrl-C
    in a terminal reaches it only through here: sent to the whole group, it would arrive twice (from the terminal
    and forwarded) and count as the second signal that stops at once without saving. (``subprocess.run`` instead
    kills its child 0.25 s after a Ctrl-C.) Signals in this process are handled only while the child runs.

    Returns:
        (the child's exit code, the name of the first signal forwarded to it or None): a caller that runs several
        commands in turn stops after a child that was stopped, instead of starting the next.
    """
    with SideBySide(poll=0.1) as kids:
        kids.start("child", cmd)
        ended = kids.wait()  # the one child, once it has ended
    return ended[0][1], kids.stopped


def run_in_turn(cmd: list[str]) -> None:
    """:func:`run_child` for scripts that run several commands one after another (benchmarks): after a child that
    was stopped, say how to continue and end the script with the child's exit code (0: it checkpointed) instead of
    starting the next command; a failed command ends it with an error naming the command."""
    rc, stopped = run_child(cmd)
    if stopped:
        print(f"stopped ({stopped}); rerun the same command to continue", flush=True)
        raise SystemExit(rc)
    if rc != 0:
        raise SystemExit(f"command failed with exit code {rc}: {' '.join(cmd)}")


class SideBySide:
    """Commands run side by side (benchmarks: several training runs on one machine), each in its own process
    group, with SIGINT and SIGTERM to this process forwarded to every running one, one for one, as
    :func:`run_child` does for one child. Used as a context manager (the forwarding is on inside it)::

        with SideBySide() as kids:
            kids.start("a", cmd_a)
            kids.start("b", cmd_b, log=Path("b.log"))
            while kids.running:
                for key, rc in kids.wait():
                    ...

    ``stopped``: the first signal forwarded (None while none came); a caller starts nothing new once it is set.
    """

    def __init__(self, poll: float = 1.0) -> None:
        self.poll = poll  # seconds between looks at the children (a benchmark's runs take hours)
        self.procs: dict[str, subprocess.Popen] = {}
        self.stopped: str | None = None
        self._signum = 0  # the first signal's number
        self._previous: dict = {}

    def __enter__(self) -> SideBySide:
        self._previous = {s: signal.signal(s, self._forward) for s in SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)

    def _forward(self, signum: int, _frame: object) -> None:
        self.stopped = self.stopped or signal.Signals(signum).name
        self._signum = self._signum or signum
        for proc in list(self.procs.values()):
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signum)

    @property
    def running(self) -> set[str]:
        return set(self.procs)

    def start(self, key: str, cmd: list[str], log: os.PathLike | None = None, env: dict | None = None) -> None:
        """Start ``cmd`` under ``key``; its output goes to the file ``log`` (appended) or, without one, to this
        process's stdout and stderr."""
        out = open(log, "ab") if log is not None else None  # the child writes to it
        try:
            self.procs[key] = subprocess.Popen(cmd, start_new_session=True, stdout=out,
                                               stderr=subprocess.STDOUT if out else None, env=env)
        finally:
            if out is not None:
                out.close()  # the child holds its own descriptor
        if self._signum:  # a stop came while it was being started: it gets it too
            with contextlib.suppress(ProcessLookupError):
                self.procs[key].send_signal(self._signum)

    def wait(self) -> list[tuple[str, int]]:
        """Wait until at least one child has ended; returns the (key, exit code) of those that have."""
        while True:
            ended = [(k, p.poll()) for k, p in self.procs.items()]
            done = [(k, rc) for k, rc in ended if rc is not None]
            if done or not self.procs:
                for k, _ in done:
                    del self.procs[k]
                return done
            time.sleep(self.poll)  # resumes after a handled signal (PEP 475)
