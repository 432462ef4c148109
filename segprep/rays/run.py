"""`segprep rays`: the ray bundle of every camera image of a store, written to group `rays`.

The job is split and made restartable by `segprep.store.sharded`, and run shard by shard by
`segprep.store.shard_job`, exactly as `segprep masks`: this process computes the Zarr shards it owns
(`shard=(K, N)`), the next one while the last is written, reading each scan once for all its views.
Everything it checks (store, dataset, masks, parameters) is checked before the group is created or
changed, so bad input writes nothing (sampling of the user's own is tried on one view first). Group
masks is held for reading while the job runs: no `masks --overwrite` replaces it under the segment
ids being copied.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np

from segprep.errors import InputError
from segprep.masks.store import read_segments, store_masks
from segprep.rays.bundle import DEFAULT_FAR, DEFAULT_NEAR, DEFAULT_SAMPLES, check_sampling, segment_ids
from segprep.rays.cover import DEFAULT_MARGIN, Camera, CoarseSampling, Sampling, min_cover, stride_rays
from segprep.rays.store import (
    GROUP,
    capacity_for,
    grid_of,
    open_rays,
    ray_columns,
    ray_parameters,
)
from segprep.store import child_groups, open_store
from segprep.store.shard_job import compute_pending_shards
from segprep.store.sharded import (
    ShardedGroup, hold_for_reading, rows_to_compute, store_identity, views_fingerprint, warn_if_left_undone)
from segprep.store.tables import StoreScans, read_view_calibration
from segprep.voxel_grid import VoxelGrid

# Test hook: seconds to sleep after each shard is written (lets tests interrupt a run between shards).
SHARD_DELAY_ENV = "SEGPREP_RAYS_SHARD_DELAY"
METHODS = ("min-cover", "stride")


def check_parameters(method: str, stride: int | None, near: float, far: float, samples: int, margin: float) -> None:
    if method not in METHODS:
        raise InputError(None, f"unknown ray mode {method!r} (expected one of {', '.join(METHODS)})")
    if method == "stride" and (stride is None or int(stride) < 1):
        raise InputError(None, f"--stride needs a positive pixel step, got {stride}")
    check_sampling(near, far, samples)
    if not 0 <= margin < 0.25:
        raise InputError(None, f"the traversal margin is a fraction of a bin in [0, 0.25), got {margin}")


def _check_resume_masks(top, where: Path, masks_id: int, mode: str, shard: tuple[int, int]) -> None:
    """A group being continued (--resume, or joined by one of N > 1 processes) must not mix segment
    ids of two different masks."""
    continued = mode == "resume" or (mode == "create" and shard[1] > 1)
    if not continued or GROUP not in child_groups(top):
        return
    try:
        rays = top[GROUP]
        if rays.attrs.get("views_fingerprint") != views_fingerprint(top["views"]):
            return  # rays of other views: ShardedGroup.open says that
        done = np.asarray(rays["done"][...], dtype=bool)
        source = np.asarray(rays["masks_source"][...], dtype=np.int64)
    except Exception:
        return
    used = set(np.unique(source[done]).tolist()) - {0}
    stale = used - {masks_id}
    if stale:
        what = ("masks that are no longer in the store" if masks_id == 0
                else "other masks (another generator or parameters)")
        raise InputError(where, f"finished views hold segment ids of {what}; recompute them with `segprep rays "
                                "--segments-only`, or all rays with --overwrite")


def run_rays(
    store: str | Path,
    root: str | Path,
    *,
    dataset: str | None = None,
    method: str = "min-cover",
    stride: int | None = None,
    near: float = DEFAULT_NEAR,
    far: float = DEFAULT_FAR,
    samples: int = DEFAULT_SAMPLES,
    grid: VoxelGrid | None = None,
    margin: float = DEFAULT_MARGIN,
    mode: str = "create",
    shard: tuple[int, int] = (0, 1),
    views_per_shard: int | None = None,
    progress: Callable[[Iterable], Iterable] = lambda it: it,
) -> dict:
    """Compute the rays of this process's shards of the store at `store`; returns a summary."""
    store, root = Path(store), Path(root)
    t_start = time.perf_counter()
    check_parameters(method, stride, near, far, samples, margin)
    opened_as = store_identity(store)  # before the store is read: a store replaced meanwhile is refused at open
    top = open_store(store, dataset=dataset, reads=("masks",))  # rays: ShardedGroup.open checks it
    dataset = top.attrs["segprep"]["dataset"]
    grid = grid or VoxelGrid.preset(dataset)
    views = top["views"]
    calib = read_view_calibration(top, store, names=("K", "T_lidar_cam"))
    K, T = calib["K"], calib["T_lidar_cam"]
    hw = np.asarray(views["hw"][...], dtype=np.int64)
    if method == "stride" and len(hw) and (int(stride) - 1) // 2 >= hw.min():  # the grid's first pixel centre
        i = int(np.argmin(hw.min(1)))
        raise InputError(None, f"--stride {stride} leaves no pixel of view {i}'s {hw[i, 1]} x {hw[i, 0]} image")
    scan_index = np.asarray(views["scan_index"][...], dtype=np.int64)
    scans = StoreScans(top, root, dataset)
    with _masks_held(store, top):  # segment ids are read from group masks as the job runs
        masks, masks_id = store_masks(top)
        _check_resume_masks(top, store / GROUP, masks_id, mode, shard)
        masks_done = np.asarray(masks["done"][...], dtype=bool) if masks is not None else None
        params = ray_parameters(method, stride if method == "stride" else None, near, far, samples, grid, margin)
        capacity = capacity_for(method, stride, scans.num_points, hw, grid)
        sampling = Sampling(grid, near, far, samples, margin)
        # a group kept (not replaced) was checked when it was made; with other parameters, opening it says so
        kept = mode != "overwrite" and GROUP in child_groups(top)
        if method == "min-cover" and len(hw) and sampling.chosen and not kept:
            # The user's sampling may be too coarse for the voxels: find out on one view before the group is
            # created or an --overwrite replaces it. That view's other problems are for its shard's process.
            try:
                min_cover(scans.points(int(scan_index[0])), Camera(K[0], T[0], (int(hw[0, 0]), int(hw[0, 1]))),
                          sampling)
            except CoarseSampling:
                raise
            except InputError:
                pass
        # every scan this run reads, before the group is created or an --overwrite replaces it
        for k in np.unique(scan_index[rows_to_compute(store, top, GROUP, len(hw), mode, shard, views_per_shard)]):
            scans.check(int(k))
        delay = float(os.environ.get(SHARD_DELAY_ENV, "0") or 0)

        per_view: list[dict] = []
        compute = 0.0

        def compute_view(i: int, data: dict, r: int) -> None:
            nonlocal compute
            pts = scans.points(int(scan_index[i]))
            cam = Camera(K[i], T[i], (int(hw[i, 0]), int(hw[i, 1])))
            t0 = time.perf_counter()
            vr = min_cover(pts, cam, sampling) if method == "min-cover" else stride_rays(pts, cam, sampling,
                                                                                          int(stride))
            compute += time.perf_counter() - t0
            per_view.append(_pack(data, r, vr, capacity, masks, masks_done, masks_id, i, cam.hw))

        with open_rays(store, params, capacity, mode=mode, shard=shard, views_per_shard=views_per_shard,
                       opened_as=opened_as) as group:
            run = compute_pending_shards(group, group.pending(), compute_view, progress=progress, delay=delay)
            complete = group.complete()

        return _summary(store, shard, method, per_view, run.skipped, run.shards_written, complete, len(hw),
                        compute, scans.read_time, time.perf_counter() - t_start, masks is not None, len(run.held))


@contextmanager
def _masks_held(store: Path, top):
    """While a job reads group masks, a `masks --overwrite` that would replace it is refused (and waits)."""
    hold = hold_for_reading(store, "masks") if "masks" in child_groups(top) else None
    try:
        yield
    finally:
        if hold is not None:
            hold.release()


def _pack(data: dict, r: int, vr, capacity: int, masks, masks_done, masks_id: int, i: int, hw) -> dict:
    n = len(vr.uv)
    if n > capacity:
        raise RuntimeError(f"view {i}: {n} rays exceed the proven capacity {capacity}: a bug")
    data["uv"][r, :n] = vr.uv
    data["direction"][r, :n] = vr.directions
    data["origin"][r] = vr.origin
    data["count"][r] = n
    data["visible_voxels"][r] = vr.visible
    data["covered_voxels"][r] = vr.covered
    filled = masks is not None and bool(masks_done[i])
    if filled:
        seg = read_segments(masks, i, hw)
        data["segment"][r, :n] = segment_ids(seg, vr.uv)
        data["masks_source"][r] = masks_id
    return {"rays": n, "visible": vr.visible, "covered": vr.covered, "seen": vr.stats.get("seen_points", 0),
            "aimed": vr.stats.get("aimed", 0), "unreachable": vr.stats.get("unreachable", 0), "segments": filled}


def _summary(store, shard, method, per_view, skipped, shards_written, complete, views, compute, reading, wall,
             have_masks, held) -> dict:
    rays = np.array([p["rays"] for p in per_view], dtype=np.int64)
    visible = np.array([p["visible"] for p in per_view], dtype=np.int64)
    covered = np.array([p["covered"] for p in per_view], dtype=np.int64)
    seen = np.array([p["seen"] for p in per_view], dtype=np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(visible > 0, covered / np.maximum(visible, 1), 1.0)
    n = len(per_view)
    return {
        "store": str(store),
        "views": views,
        "shard": f"{shard[0]}/{shard[1]}",
        "mode": method,
        "processed": n,
        "skipped": skipped,
        "shards_written": shards_written,
        "shards_left_to_others": held,
        "done_in_store": complete,
        "rays_mean": float(rays.mean()) if n else 0.0,
        "rays_median": float(np.median(rays)) if n else 0.0,
        "rays_total": int(rays.sum()),
        "seen_points_total": int(seen.sum()),
        "visible_total": int(visible.sum()),
        "covered_total": int(covered.sum()),
        "worst_coverage": float(ratio.min()) if n else 1.0,
        "aimed_total": int(sum(p["aimed"] for p in per_view)),
        "unreachable_total": int(sum(p["unreachable"] for p in per_view)),
        "with_segments": int(sum(p["segments"] for p in per_view)),
        "have_masks": have_masks,
        "compute_s": compute,
        "read_s": reading,
        "wall_s": wall,
    }


# ---- --segments-only -----------------------------------------------------------------------

def run_segments_only(
    store: str | Path,
    *,
    dataset: str | None = None,
    shard: tuple[int, int] = (0, 1),
    progress: Callable[[Iterable], Iterable] = lambda it: it,
) -> dict:
    """(Re)fill the segment ids of finished rays from the store's masks; the rays stay as they are."""
    store = Path(store)
    t_start = time.perf_counter()
    opened_as = store_identity(store)
    top = open_store(store, dataset=dataset, reads=("masks", GROUP))
    if GROUP not in child_groups(top):
        raise InputError(store, "has no rays group (run `segprep rays` first)")
    with _masks_held(store, top):
        masks, masks_id = store_masks(top)
        if masks is None:
            raise InputError(store, "has no masks group (run `segprep masks` first)")
        try:
            existing = dict(top[GROUP].attrs)
            params = existing["parameters"]
            capacity = int(existing["capacity"])
            per_shard = int(existing["views_per_shard"])
        except Exception as e:
            raise InputError(store / GROUP, f"cannot read the rays group ({type(e).__name__}: {e})") from None
        attributes = {k: v for k, v in existing.items() if k not in ("count", "views_per_shard", "views_fingerprint")}
        hw = np.asarray(top["views"]["hw"][...], dtype=np.int64)
        masks_done = np.asarray(masks["done"][...], dtype=bool)
        grid_of(params)  # refuses a group whose grid cannot be read
        filled = unchanged = waiting = not_computed = shards_written = 0
        held: list[int] = []  # shards another process was writing
        group = ShardedGroup.open(store, GROUP, ray_columns(capacity), attributes, mode="resume", shard=shard,
                                  views_per_shard=per_shard, recompute_lost=False,
                                  opened_as=opened_as)
        with group:
            owned = group.owned_shards()
            for j in progress(owned):
                rows = group.shard_rows(j)
                if not group.shard_done(j).any():  # not computed yet: its lock is for the rays job that computes it
                    not_computed += len(rows)
                    continue
                claim = group.claim_unless_held(j, held)
                if claim is None:  # another process writes it: left to it
                    continue
                with ExitStack() as claimed:
                    claimed.push(claim)
                    done = group.shard_done(j)  # a shard cut short: the rays job's --resume computes the rest
                    not_computed += int(np.count_nonzero(~done))
                    data = group.read(j)
                    changed = False
                    for r, i in enumerate(rows):
                        if not done[r]:
                            continue
                        if not masks_done[i]:
                            waiting += 1
                            continue
                        if int(data["masks_source"][r]) == masks_id:
                            unchanged += 1
                            continue
                        n = int(data["count"][r])
                        seg = read_segments(masks, i, hw[i])
                        data["segment"][r] = 0
                        data["segment"][r, :n] = segment_ids(seg, data["uv"][r, :n])
                        data["masks_source"][r] = masks_id
                        filled += 1
                        changed = True
                    if changed:
                        group.write(j, data, done=done)
                        shards_written += 1
            warn_if_left_undone(group, held)
        return {"store": str(store), "shard": f"{shard[0]}/{shard[1]}", "filled": filled, "unchanged": unchanged,
                "shards_left_to_others": len(held),
                "waiting_for_masks": waiting, "not_computed": not_computed, "shards_written": shards_written,
                "wall_s": time.perf_counter() - t_start}
