"""Signals: Ctrl-C held back over a write that an interrupt would corrupt rather than stop, and the stop
request (SIGTERM, SIGUSR1) of a cluster's scheduler turned into a flag a loop can act on."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

__all__ = ["STOP_SIGNALS", "StopRequest", "Stopped", "deferred_interrupts", "stop_requests", "stops_raise"]

# SLURM sends SIGTERM before killing a preempted or timed-out job (and SIGUSR1 with --signal=USR1@SECONDS);
# torchrun forwards SIGTERM to its workers.
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGUSR1") if hasattr(signal, name))


@contextmanager
def deferred_interrupts() -> Iterator[None]:
    """A SIGINT that arrives inside the block is acted on when the block ends, as it would have been.

    torch.save's zip writer turns a KeyboardInterrupt raised in its write callback into a RuntimeError
    ("unexpected pos"), so a checkpoint being written when the user presses Ctrl-C would end the run as a
    failure instead of an interrupt. Only the main thread can change signal handlers; elsewhere, or when
    SIGINT's handler was not set from Python, the block runs unguarded."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if previous is None:
        yield
        return
    held: list = []
    signal.signal(signal.SIGINT, lambda signum, frame: held.append(frame))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if held:
        if callable(previous):
            previous(signal.SIGINT, held[0])  # default_int_handler: KeyboardInterrupt
        elif previous == signal.SIG_DFL:
            os.kill(os.getpid(), signal.SIGINT)


@dataclass
class StopRequest:
    """The first stop signal received while `stop_requests` was active (None: none)."""

    signal: int | None = None

    @property
    def name(self) -> str | None:
        return None if self.signal is None else signal.Signals(self.signal).name


@contextmanager
def stop_requests(signums: tuple[int, ...] = STOP_SIGNALS) -> Iterator[StopRequest]:
    """Within the block, `signums` do not kill the process: the first one received is recorded in the yielded
    StopRequest, for the caller to finish what it is doing and stop cleanly. The previous handlers are
    restored when the block ends. Outside the main thread (no handler can be set) nothing is caught."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def record(signum, frame):
        if request.signal is None:
            request.signal = signum

    previous = {s: signal.signal(s, record) for s in signums}
    try:
        yield request
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)


class Stopped(BaseException):
    """A stop signal turned into an exception, as Ctrl-C is into KeyboardInterrupt (and, like it, no Exception:
    no `except Exception` of the library mistakes it for a failure of what it was doing)."""

    def __init__(self, signum: int):
        self.signal = signum
        super().__init__(signal.Signals(signum).name)

    @property
    def name(self) -> str:
        return signal.Signals(self.signal).name


@contextmanager
def stops_raise(signums: tuple[int, ...] = STOP_SIGNALS) -> Iterator[None]:
    """Within the block, the first of `signums` raises Stopped where the main thread is (later ones are
    ignored, so that the cleanup it runs is not cut short). For jobs whose every write is atomic and whose
    Ctrl-C path already finishes the write in flight (masks, rays): a scheduler's SIGTERM then ends them as
    Ctrl-C does, with a line saying so, instead of killing them silently."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised = []

    def stop(signum, frame):
        if not raised:
            raised.append(signum)
            raise Stopped(signum)

    previous = {s: signal.signal(s, stop) for s in signums}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
