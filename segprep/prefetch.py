"""Items read ahead in background threads (images for `segprep masks`, scans for eval, predict and the
training's validation), so that the main thread computes while the next items load.

Threads, not processes: reading files and decoding them into numpy arrays releases the GIL, and forking a
process that already runs threads (a DDP process group, zarr's I/O loop, DataLoader feeder threads) can leave
the child waiting on a lock that one of those threads held at the fork.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

__all__ = ["Prefetcher"]


class Prefetcher:
    """load(i) of the keys of `order`, in that order, up to `depth` ahead, in `workers` threads; get(i) returns
    it (or raises what load raised), discard(i) skips it."""

    def __init__(self, load: Callable[[Any], Any], order: Sequence, depth: int = 4, workers: int = 2):
        self.load, self.order, self.depth = load, order, max(1, depth)
        self.pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="segprep-read")
        self.pending: dict[Any, Future] = {}
        self.next = 0
        self._fill()

    def _fill(self) -> None:
        while self.next < len(self.order) and len(self.pending) < self.depth:
            i = self.order[self.next]
            self.pending[i] = self.pool.submit(self.load, i)
            self.next += 1

    def get(self, i):
        future = self.pending.pop(i)
        self._fill()
        return future.result()

    def discard(self, i) -> None:
        future = self.pending.pop(i, None)
        if future is not None:
            future.cancel()
        self._fill()

    def close(self) -> None:
        """Cancel what has not started, wait for the loads running (their results are dropped)."""
        for f in self.pending.values():
            f.cancel()
        self.pool.shutdown(wait=True, cancel_futures=True)
