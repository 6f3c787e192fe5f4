"""Stopping a run is an event, not an exception.

SIGINT (Ctrl-C) and SIGTERM (what ``timeout`` and job schedulers send) only set a flag on a :class:`StopRequest`;
the loops check it at their safe points (after an agent step, an update, an offline iteration; an evaluation is
abandoned at its next agent step and runs again on resume), write a consistent checkpoint and return normally.
Raising from the signal handler, as before, threw the exception into whatever ran at that moment: half an update
(world-model step applied, policy step not), or a compiled graph calling our C++ kernels, where it surfaced as an
unrelated ``RuntimeError`` from inductor's shims.

A second SIGINT/SIGTERM while a stop is pending stops at once: the handler raises ``KeyboardInterrupt`` (nothing
is saved then; the last checkpoint stays as it was).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequest:
    """A flag shared by a run's loops. ``bool(stop)`` is True once a stop was requested (by a signal while
    :meth:`handle_signals` is active, or by :meth:`request`)."""

    def __init__(self) -> None:
        self.reason: str | None = None  # "SIGINT", "SIGTERM" or the reason given to request()
        self.count = 0  # signals received while handling them
        self._exit_message: str | None = None  # set by nothing_to_save()

    def __bool__(self) -> bool:
        return self.reason is not None

    @property
    def forced(self) -> bool:
        """A second signal arrived: the run was stopped at once, not at a safe point."""
        return self.count >= 2

    def request(self, reason: str = "request") -> None:
        """Ask the loop to stop at its next safe point (what the signal handler does; also usable from code)."""
        if self.reason is None:
            self.reason = reason

    def _handler(self, signum: int, frame) -> None:
        self.count += 1
        self.request(signal.Signals(signum).name)
        if self._exit_message is not None:
            # The run's state is its last checkpoint (or nothing yet): exit now instead of waiting for the code
            # running, typically a compile that may take minutes, to reach a safe point. Logs are flushed row by row.
            with contextlib.suppress(OSError):
                os.write(2, f"\nstopped ({self.reason}) {self._exit_message}\n".encode())
            os._exit(0)
        if self.count >= 2:
            raise KeyboardInterrupt
        # os.write, not print: a handler that prints can re-enter a half-written buffered stream.
        with contextlib.suppress(OSError):
            os.write(2, f"\n{self.reason}: stopping at the next safe point (a checkpoint is written); "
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
