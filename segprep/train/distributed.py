"""The processes of a DDP run: who is who, and failing together where each one checks its input.

A process that raises while the others go on to a collective (a barrier, DDP's first broadcast) leaves
them there: with gloo they fail when its connection closes, each with a misleading line of its own
("Connection closed by peer", exit 1); a collective waiting for a process that is still alive (a caller
that caught the error) or, with NCCL, for one that has exited, waits for the timeout or for torchrun.
`failing_together` puts an agreement at the end of such a block (one all-reduce of a flag; the errors are
gathered only when one failed), so every process learns whether any failed and all stop there with the
first failure's error.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist

from segprep.errors import PeerFailure, failure_line

__all__ = ["DistInfo", "any_process", "collective_device", "failing_together"]


@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialized_here: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls) -> DistInfo:
        """torchrun's RANK, WORLD_SIZE, LOCAL_RANK (a single process without them)."""
        return cls(int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1")),
                   int(os.environ.get("LOCAL_RANK", "0")))


@contextmanager
def failing_together(info: DistInfo) -> Iterator[None]:
    """Run the block on every process, then agree: if it raised anywhere, it raises everywhere.

    The lowest failing rank raises its own exception; every other process raises PeerFailure naming
    that rank (so an error every process meets is reported once). The block must not hold a collective:
    a process that failed before it would never join. Single process: the block runs as it is."""
    if info.world_size == 1:
        yield
        return
    failure = None
    try:
        yield
    except Exception as e:  # noqa: BLE001 -- every kind of failure is agreed on, then raised again
        failure = e  # (not Ctrl-C or SystemExit: they reach every process of a torchrun job anyway)
    gathered: list = [None] * info.world_size
    try:
        anyone = any_process(failure is not None, info)  # the usual answer, no, in one small all-reduce
        if anyone:
            dist.all_gather_object(gathered, None if failure is None else failure_line(failure))
    except Exception as e:  # a peer already gone: this process's own error, if any, is still the one to tell
        if failure is not None:
            raise failure from e
        raise
    if not anyone:
        if failure is not None:  # (cannot be: this process's own flag is in the maximum)
            raise failure
        return
    first = next(rank for rank, line in enumerate(gathered) if line is not None)
    if first == info.rank:
        raise failure
    raise PeerFailure(first, *gathered[first], this_rank=info.rank)


def any_process(flag: bool, info: DistInfo) -> bool:
    """Whether `flag` is true on any process: the same answer on every one."""
    if info.world_size == 1:
        return flag
    t = torch.tensor([float(flag)], device=collective_device())
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def collective_device() -> str:
    """Where tensors of a collective must be: NCCL's on this process's current CUDA device, gloo's on the CPU."""
    return f"cuda:{torch.cuda.current_device()}" if dist.get_backend() == "nccl" else "cpu"
