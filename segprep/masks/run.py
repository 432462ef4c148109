"""`segprep masks`: run a mask generator on every camera image of a store and write group `masks`.

The job is split and made restartable by `segprep.store.sharded`, and run shard by shard by
`segprep.store.shard_job`: this process computes the Zarr shards it owns (`shard=(K, N)`). Three
things overlap: background threads read and decode the next images, the generator (main thread)
works on the current one, and a writer thread compresses and writes the previous shard.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from segprep.datasets.image_files import EMPTY_IMAGE, read_image
from segprep.errors import InputError, file_stat
from segprep.masks.store import open_masks, pack
from segprep.prefetch import Prefetcher
from segprep.store import open_store
from segprep.store.shard_job import compute_pending_shards
from segprep.store.sharded import rows_to_compute, store_identity

# Test hook: seconds to sleep after each shard is written (lets tests interrupt a run between shards).
SHARD_DELAY_ENV = "SEGPREP_MASKS_SHARD_DELAY"


def _check_images_exist(store: Path, top, root: Path, images: list[str], mode: str, shard: tuple[int, int],
                        per_shard: int | None) -> None:
    """Fail fast, before the group is created or changed, when an image this run needs is missing or empty."""
    for i in np.flatnonzero(rows_to_compute(store, top, "masks", len(images), mode, shard, per_shard)):
        if file_stat(root / images[i], "image not found").st_size == 0:
            raise InputError(root / images[i], EMPTY_IMAGE)


def run_masks(
    store: str | Path,
    root: str | Path,
    generator,
    *,
    dataset: str | None = None,
    mode: str = "create",
    shard: tuple[int, int] = (0, 1),
    views_per_shard: int | None = None,
    prefetch: int = 4,
    progress: Callable[[Iterable], Iterable] = lambda it: it,
) -> dict:
    """Compute the masks of this process's shards of the store at `store`; returns a summary.

    `root` is the dataset root the views' image paths are relative to. `mode` is "create",
    "resume" or "overwrite" (see segprep.store.sharded). `views_per_shard` None: the existing
    group's, or segprep.store.sharded.default_views_per_shard for a new one. Bad input raises InputError before that
    view's shard is written; shards finished before stay written and done.
    """
    store, root = Path(store), Path(root)
    t_start = time.perf_counter()
    opened_as = store_identity(store)  # before the views are read: a store replaced meanwhile is refused at open
    top = open_store(store, dataset=dataset, reads=())  # its own group: open_masks checks it
    images = top["views"]["image"][...].tolist()
    hw = np.asarray(top["views"]["hw"][...], dtype=np.int64)
    delay = float(os.environ.get(SHARD_DELAY_ENV, "0") or 0)
    _check_images_exist(store, top, root, images, mode, shard, views_per_shard)

    counts: list[int] = []
    timings = {"encoder": 0.0, "decoder": 0.0, "post": 0.0}
    waited = 0.0

    with open_masks(store, top, generator, mode=mode, shard=shard, views_per_shard=views_per_shard,
                    opened_as=opened_as) as group:
        kmax = int(group.group.attrs["kmax"])
        pending = group.pending()
        order = [i for rows in pending[0].values() for i in rows]
        reader = Prefetcher(lambda i: read_image(root / images[i], tuple(hw[i])), order, depth=prefetch)

        def compute_view(i: int, data: dict, r: int) -> None:
            nonlocal waited
            t0 = time.perf_counter()
            rgb = reader.get(i)
            waited += time.perf_counter() - t0
            seg = generator(rgb)
            counts.append(pack(seg, tuple(hw[i]), data, r, kmax, str(root / images[i])))
            for key in timings:
                timings[key] += float(seg.timings.get(key, 0.0))

        try:
            run = compute_pending_shards(group, pending, compute_view, progress=progress, discard=reader.discard,
                                         delay=delay)
        finally:
            reader.close()
        complete = group.complete()

    return {
        "views": len(images),
        "shard": f"{shard[0]}/{shard[1]}",
        "processed": len(counts),
        "skipped": run.skipped,
        "shards_written": run.shards_written,
        "shards_left_to_others": len(run.held),
        "masks_mean": float(np.mean(counts)) if counts else 0.0,
        "masks_median": float(np.median(counts)) if counts else 0.0,
        "timings": timings,
        "read_wait": waited,
        "wall": time.perf_counter() - t_start,
        "done_in_store": complete,
    }
