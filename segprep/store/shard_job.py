"""The loop of a sharded job (`segprep masks`, `segprep rays`): this process's shards, one at a time.

For each owned shard with views still to compute: claim it (a shard another process holds is left to
that process), compute its views not done (those done meanwhile are kept), write it. Shard j is
written by a background thread while shard j + 1 is computed: at most one write is in flight, and
shard j's lock is held until its done flags are on disk. A shard computed completely is written even
when a later one fails; one cut short (Ctrl-C, a stop signal, an error) is written with the views it finished.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field

import numpy as np

from segprep.errors import SegprepWarning
from segprep.interrupts import deferred_interrupts
from segprep.store.sharded import ShardedGroup, warn_if_left_undone


@dataclass
class ShardsComputed:
    """What `compute_pending_shards` did. `skipped`: this process's views found done; `held`: the shards another
    process was writing, left to it."""

    skipped: int = 0
    shards_written: int = 0
    held: list[int] = field(default_factory=list)


def _write_and_release(group: ShardedGroup, j: int, data: dict, claim, done: np.ndarray) -> None:
    try:
        group.write(j, data, done)
    finally:
        claim.__exit__(None, None, None)


def _keep_finished(group: ShardedGroup, j: int, data: dict, finished: np.ndarray, wait_for_write) -> None:
    """Write the views shard j finished before what is being raised; a failure to is a warning line, so that the
    error (or stop) being raised stays the one told."""
    try:
        with deferred_interrupts():
            wait_for_write()  # at most one write at a time
            group.write(j, data, finished)
    except Exception as e:  # noqa: BLE001 - any failure: the raised error stays the one told
        warnings.warn(SegprepWarning(f"{group.path}: the views finished of shard {j} were not kept "
                                     f"({type(e).__name__}: {e})"), stacklevel=3)


def compute_pending_shards(
    group: ShardedGroup,
    pending: tuple[dict[int, list[int]], int],
    compute_view: Callable[[int, dict[str, np.ndarray], int], None],
    *,
    progress: Callable[[Iterable], Iterable] = lambda it: it,
    discard: Callable[[int], None] = lambda i: None,
    delay: float = 0.0,
) -> ShardsComputed:
    """Compute and write this process's shards of `group` with views not done.

    `pending`: group.pending(), read by the caller (to prefetch what it plans). `compute_view(i, data, r)`
    fills row r of `data` (the shard's columns, ShardedGroup.refill) for view i.
    `progress` wraps the views to compute (a progress bar; it is advanced past views not computed too).
    `discard(i)`: view i is not computed here after all (done meanwhile, or its shard left to another
    process), for a prefetcher to drop it. `delay`: seconds to sleep after each shard is on disk (a test
    hook: it lets tests interrupt a job between shards).
    """
    plan, skipped = pending
    result = ShardsComputed(skipped=skipped)
    ticks = iter(progress([i for rows in plan.values() for i in rows]))
    writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="segprep-write")
    in_flight: Future | None = None
    write_failed = False

    def wait_for_write() -> None:
        nonlocal in_flight, write_failed
        if in_flight is not None:
            wait([in_flight])  # a Ctrl-C here leaves it in flight: the next wait still waits for it
            future, in_flight = in_flight, None
            write_failed = future.exception() is not None
            future.result()

    try:
        for j, rows in plan.items():
            claim = group.claim_unless_held(j, result.held)
            if claim is None:
                for i in rows:
                    next(ticks, None)
                    discard(i)
                continue
            data = finished = None
            try:
                done = group.shard_done(j)  # another process may have finished some meanwhile
                start = group.shard_rows(j).start
                data = None if all(done[i - start] for i in rows) else group.refill(j, done)  # keeps those done
                finished = done.copy()
                for i in rows:
                    next(ticks, None)
                    if done[i - start]:
                        discard(i)
                        result.skipped += 1
                    else:
                        compute_view(i, data, i - start)
                        finished[i - start] = True
                wait_for_write()
            except BaseException:  # an interrupt, a stop signal, bad input: keep the views this shard finished
                try:  # (unless the disk refused the shard before: its error is the one to tell)
                    if not write_failed and finished is not None and (finished & ~done).any():
                        _keep_finished(group, j, data, finished, wait_for_write)
                finally:
                    claim.__exit__(None, None, None)
                raise
            if data is None:
                claim.__exit__(None, None, None)
                continue
            with deferred_interrupts():  # the claim is the write's to release from here on
                # done flags: those at the claim and the views computed (a view undone since the plan stays undone)
                in_flight = writer.submit(_write_and_release, group, j, data, claim, finished)
            result.shards_written += 1
            if delay:
                wait_for_write()
                time.sleep(delay)
        for _ in ticks:  # let a progress bar finish
            pass
        wait_for_write()
        warn_if_left_undone(group, result.held)
    finally:
        try:
            wait_for_write()
        finally:
            writer.shutdown(wait=True)
    return result
