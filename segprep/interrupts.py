"""Signals: Ctrl-C held back over a write that an interrupt would corrupt rather than stop, and the stop
request (SIGTERM, SIGUSR1) of a cluster's scheduler turned into a flag a loop can act on."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

__all__ = ["DEFERRED", "STOP_SIGNALS", "StopRequest", "Stopped", "deferred_interrupts", "stop_requests", "stops_raise"]

# SLURM sends SIGTERM before killing a preempted or timed-out job (and SIGUSR1 with --signal=USR1@SECONDS);
# torchrun forwards SIGTERM to its workers.
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGUSR1") if hasattr(signal, name))


# SIGCHLD: torch's handler (set while DataLoader workers run) raises when a worker died
DEFERRED = (signal.SIGINT,) + STOP_SIGNALS + ((signal.SIGCHLD,) if hasattr(signal, "SIGCHLD") else ())


@contextmanager
def deferred_interrupts() -> Iterator[None]:
    """A SIGINT, or a stop signal or SIGCHLD with a Python handler (`stops_raise`'s, `stop_requests`', torch's),
    that arrives inside the block is acted on when the block ends, as it would have been.

    torch.save's zip writer turns an exception raised in its write callback (the KeyboardInterrupt of Ctrl-C,
    torch's "DataLoader worker ... is killed" from its SIGCHLD handler) into a RuntimeError ("unexpected pos"),
    so a checkpoint being written would end the run as an unexplained failure. Only the main thread can change
    signal handlers; elsewhere, or for a handler not set from Python, the block runs unguarded."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in DEFERRED}
    # SIGINT's default action is replayed too; the others' (killing, ignoring, SIG_IGN's auto-reaping) is left alone
    guarded = {s: h for s, h in previous.items() if h is not None and (s == signal.SIGINT or callable(h))}
    held: dict = {}
    for s in guarded:
        signal.signal(s, lambda signum, frame: held.setdefault(signum, frame))
    try:
        yield
    finally:
        for s, handler in guarded.items():
            signal.signal(s, handler)
    for s, frame in held.items():  # in the order they came
        handler = guarded[s]
        if callable(handler):
            handler(s, frame)  # default_int_handler: KeyboardInterrupt
        elif handler == signal.SIG_DFL:
            os.kill(os.getpid(), s)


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
        _restore(previous, record)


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
def stops_raise(signums: tuple[int, ...] = STOP_SIGNALS) -> Iterator[StopRequest]:
    """Within the block, the first of `signums` raises Stopped where the main thread is (later ones are
    ignored, so that the cleanup it runs is not cut short), and is recorded in the yielded StopRequest: Python
    code that catches the Stopped may raise another error instead (an import it cut short raises TypeError).
    For jobs whose every write is atomic and whose Ctrl-C path already finishes the write in flight
    (calib, masks, rays, synth, export-sam): a scheduler's SIGTERM then ends them as Ctrl-C does, with a line
    saying so, instead of killing them silently."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def stop(signum, frame):
        if request.signal is None:
            request.signal = signum
            raise Stopped(signum)

    previous = {s: signal.signal(s, stop) for s in signums}
    try:
        yield request
    finally:
        _restore(previous, stop)


def _restore(previous: dict, ours) -> None:
    """Put the `previous` handlers back where `ours` is still set; one set inside the block is kept (the CLI's
    ignore_stops once the command is done: restoring the default in between would let a stop signal kill the
    process silently)."""
    for s, handler in previous.items():
        if signal.getsignal(s) is ours:
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
