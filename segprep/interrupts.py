"""Ctrl-C held back over a write that an interrupt would corrupt rather than stop."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["deferred_interrupts"]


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
