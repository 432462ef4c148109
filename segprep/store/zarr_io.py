"""zarr does its reads and writes as tasks on an event loop of its own thread, and a failed write does not
cancel its siblings (asyncio.gather): they go on creating and renaming files after the error has reached
the caller. A build directory removed at once would get those files back."""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path

from zarr.core.sync import sync


async def _others_done(timeout: float) -> None:
    me = asyncio.current_task()
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    # a task can start others (nested gathers): wait until none is left
    while (pending := [t for t in asyncio.all_tasks() if t is not me]) and loop.time() < deadline:
        await asyncio.wait(pending, timeout=deadline - loop.time())


def settle_zarr_io(timeout: float = 10.0) -> None:
    """Wait until zarr's I/O loop runs no task (those a failed write left running finish), up to `timeout` s."""
    sync(_others_done(timeout))


def remove_failed_build(path: Path) -> None:
    """Delete a directory a failed zarr write was building, once zarr's writes into it have ended."""
    settle_zarr_io()
    shutil.rmtree(path, ignore_errors=True)
