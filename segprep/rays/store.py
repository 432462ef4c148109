"""Group `rays` of a store: the precomputed ray bundle of every camera image.

Layout (schemas/rays.schema.json): V views, at most Rmax rays per view (attribute `capacity`):

    uv              (V, Rmax, 2) float32   continuous pixel coordinates (u, v) of each ray; NaN beyond count
    direction       (V, Rmax, 3) float32   unit direction in the LiDAR frame; NaN beyond count
    segment         (V, Rmax) uint16       mask segment id under the ray, masks/segments[i, floor(v), floor(u)];
                                           0 = no segment there, or not filled (masks_source == 0)
    origin          (V, 3) float64         camera centre at capture time in the LiDAR frame (views/T_lidar_cam[:3, 3])
    count           (V,) int32             R_i, rays of view i (rows 0 .. R_i - 1 are used)
    visible_voxels  (V,) int32             visible voxels of view i
    covered_voxels  (V,) int32             visible voxels traversed by at least one of its rays
    masks_source    (V,) int64             id of the masks the segment ids came from (`masks_source_id`), 0 = none
    done            (V,) bool              view i is complete

Rmax is a proven bound: --min-cover picks at most one ray per visible voxel, and a view has at
most as many visible voxels as its scan has points, so Rmax = max(scans/num_points) (capped at the
grid's voxel count); --stride N: the largest number of grid pixels of any view.

Sharded per `segprep.store.sharded` (`views_per_shard` views per shard file).
Attributes: count, views_per_shard, views_fingerprint, parameters (mode, stride, near, far,
samples, grid, range, margin), capacity, pixels, segments.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from segprep.errors import InputError
from segprep.masks.store import masks_source_id  # noqa: F401 - named by SEGMENTS_NOTE
from segprep.rays.bundle import RayBundle, check_sampling, stride_count
from segprep.store.sharded import Column, ShardedGroup
from segprep.voxel_grid import VoxelGrid

GROUP = "rays"
# The note's text is a recorded attribute (a run with another one may not continue a group): it keeps naming
# segprep.rays.store.masks_source_id, which is therefore still importable from here.
SEGMENTS_NOTE = ("segment = masks/segments[view, floor(v), floor(u)] of the masks identified by masks_source "
                 "(segprep.rays.store.masks_source_id); views with masks_source 0 had no finished masks when their "
                 "rays were computed: fill them with `segprep rays --segments-only` once masks exist")


def ray_columns(capacity: int) -> list[Column]:
    nan = float("nan")
    return [
        Column("uv", "float32", (capacity, 2), nan),
        Column("direction", "float32", (capacity, 3), nan),
        Column("segment", "uint16", (capacity,), 0),
        Column("origin", "float64", (3,), nan),
        Column("count", "int32", (), 0),
        Column("visible_voxels", "int32", (), 0),
        Column("covered_voxels", "int32", (), 0),
        Column("masks_source", "int64", (), 0),
    ]


def ray_parameters(method: str, stride: int | None, near: float, far: float, samples: int, grid: VoxelGrid,
                   margin: float) -> dict:
    return {
        "mode": method,
        "stride": None if stride is None else int(stride),
        "near": float(near),
        "far": float(far),
        "samples": int(samples),
        "grid": list(grid.size),
        "range": list(grid.lo) + list(grid.hi),
        "margin": float(margin) if method == "min-cover" else None,
    }


def ray_attributes(parameters: dict, capacity: int) -> dict:
    stride = parameters["mode"] == "stride"
    return {
        "parameters": parameters,
        "capacity": int(capacity),
        "pixels": "pixel centres (i + 0.5, j + 0.5) of a regular grid" if stride else
                  "continuous sub-pixel positions: exact projections of points, plus rays aimed inside voxels",
        "segments": SEGMENTS_NOTE,
    }


def capacity_for(method: str, stride: int | None, num_points: np.ndarray, hw: np.ndarray, grid: VoxelGrid) -> int:
    """Rmax, a hard bound of the rays per view (see the module doc)."""
    if method == "stride":
        return max([1] + [stride_count(tuple(int(x) for x in s), int(stride)) for s in hw])
    return int(max(1, min(int(np.max(num_points)) if len(num_points) else 1, grid.n_voxels)))


def grid_of(parameters: dict) -> VoxelGrid:
    r = parameters["range"]
    return VoxelGrid(tuple(parameters["grid"]), tuple(r[:3]), tuple(r[3:]))


def parameter_problem(parameters: dict) -> str | None:
    """What makes a rays group's recorded parameters unusable (an edited store: near / far / samples, the grid), or
    None; what the schema cannot say (finite numbers, far above near)."""
    try:
        check_sampling(parameters["near"], parameters["far"], parameters["samples"])
        grid_of(parameters)
    except InputError as e:
        return f"parameters: {e.problem}"
    return None


def open_rays(store: str | Path, parameters: dict, capacity: int, *, mode: str = "create",
              shard: tuple[int, int] = (0, 1), views_per_shard: int | None = None,
              opened_as: tuple[int, int] | None = None) -> ShardedGroup:
    """Group rays of the store, through ShardedGroup.open; views_per_shard None: the group's, or
    segprep.store.sharded.default_views_per_shard for a new one."""
    return ShardedGroup.open(store, GROUP, ray_columns(capacity), ray_attributes(parameters, capacity), mode=mode,
                             shard=shard, views_per_shard=views_per_shard, opened_as=opened_as)


# ---- reading ------------------------------------------------------------------------------

RAY_COLUMNS = ("done", "count", "origin", "uv", "direction", "segment", "visible_voxels", "covered_voxels")


def load_view_rays(rays, i: int) -> RayBundle:
    """View i of a rays group as a RayBundle (rows beyond its count dropped)."""
    return load_views_rays(rays, [i])[0]


def _group_path(rays) -> Path:
    """The rays group's directory, for error lines (a group, or a mapping of its arrays)."""
    return Path(getattr(rays["done"].store, "root", "")) / GROUP


def load_views_rays(rays, views: list[int], uv: bool = True) -> list[RayBundle]:
    """The RayBundles of `views` (store rows; a scan's views are consecutive rows) from a rays group, or from a
    mapping of its RAY_COLUMNS arrays opened once (each `rays[name]` of a group reads the array's metadata).
    One read per column covers the rows min(views) .. max(views): a view per read costs a Zarr round trip
    each, most of a training item's time. Without `uv` the bundles' uv are None (training's: a third less read)."""
    if not views:
        return []
    lo, hi = min(views), max(views) + 1
    try:
        head = {name: np.asarray(rays[name][lo:hi]) for name in ("done", "count", "origin", "visible_voxels",
                                                                  "covered_voxels")}
        capacity = rays["direction"].shape[1]
        for i in views:
            if not bool(head["done"][i - lo]):
                raise InputError(None, f"rays of view {i} have not been computed")
            if not 0 <= int(head["count"][i - lo]) <= capacity:  # an edited count would read fill values as rays
                raise InputError(_group_path(rays),
                                 f"view {i}: count {int(head['count'][i - lo])} outside 0..{capacity} (the group's "
                                 "capacity); recompute the rays with `segprep rays --overwrite`")
        width = int(head["count"][[i - lo for i in views]].max())
        per_ray = ("uv", "direction", "segment") if uv else ("direction", "segment")
        rows = {name: np.asarray(rays[name][lo:hi, :width]) for name in per_ray}
    except (ValueError, RuntimeError) as e:  # a chunk that fails its checksum or codec
        where = _group_path(rays)
        which = f"view {lo}" if hi - lo == 1 else f"views {lo}..{hi - 1}"
        raise InputError(where, f"cannot read the rays of {which} (corrupt chunk: {e}); recompute them with "
                                "`segprep rays --overwrite`") from None
    out = []
    for i in views:
        r, n = i - lo, int(head["count"][i - lo])
        d = rows["direction"][r, :n]
        with np.errstate(invalid="ignore", over="ignore"):
            unit = np.abs(np.einsum("ij,ij->i", d, d, dtype=np.float64) - 1.0) < 1e-4  # False for NaN
        if not (unit.all() and np.isfinite(head["origin"][r]).all()):
            what = "a direction that is not a unit vector" if not unit.all() else "a non-finite origin"
            raise InputError(_group_path(rays),
                             f"view {i} has {what} (an edited or corrupt store); recompute the rays with "
                             "`segprep rays --overwrite`")
        out.append(RayBundle(uv=rows["uv"][r, :n] if uv else None, origin=head["origin"][r],
                             directions=rows["direction"][r, :n], segment=rows["segment"][r, :n],
                             visible=int(head["visible_voxels"][r]), covered=int(head["covered_voxels"][r])))
    return out
