"""What a store holds, for `segprep inspect`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from segprep.errors import InputError
from segprep.store.integrity import EVERY_CHUNK_STORED, corrupt_files
from segprep.store.store import child_groups


def group_summary(group: zarr.Group) -> dict:
    """Rows, arrays and completeness of one store group.

    A group is complete when it has all its rows; groups filled view by view (masks, rays) carry
    a boolean `done` array, and their completeness is its mean.
    """
    count = int(group.attrs.get("count", 0))
    arrays = {name: (a.shape, str(a.dtype)) for name, a in sorted(group.arrays())}
    finished = np.asarray(group["done"][...], dtype=bool) if "done" in arrays else None
    done = count if finished is None else int(np.count_nonzero(finished))
    params = {k: v for k, v in group.attrs.items() if k not in ("count", EVERY_CHUNK_STORED)}  # what, not how
    out = {"count": count, "done": done, "arrays": arrays, "attributes": params}
    if finished is not None and "visible_voxels" in arrays and "covered_voxels" in arrays:  # rays: over finished views
        out["visible_voxels"] = int(group["visible_voxels"][...][finished].sum())
        out["covered_voxels"] = int(group["covered_voxels"][...][finished].sum())
    return out


def ray_segment_sources(root: zarr.Group) -> dict:
    """Finished rays views by where their mask segment ids came from: the store's masks, other masks
    (stale: replaced since), or none (no finished masks when the rays were computed)."""
    from segprep.masks.store import masks_source_id

    rays = root["rays"]
    source = np.asarray(rays["masks_source"][...], dtype=np.int64)[np.asarray(rays["done"][...], dtype=bool)]
    current = masks_source_id(root["masks"]) if "masks" in child_groups(root) else 0
    none = int(np.count_nonzero(source == 0))
    ours = int(np.count_nonzero(source == current)) if current else 0
    return {"store_masks": ours, "other_masks": len(source) - none - ours, "none": none}


def store_summary(root: zarr.Group, problems: dict[str, InputError] | None = None) -> dict:
    """Root attributes and a `group_summary` per child group, groups in name order; a group of `problems`
    (segprep.store.store.group_problems) is `{"problem": its error line}` instead."""
    problems = problems or {}
    groups = {}
    for name in sorted(child_groups(root) | set(problems)):
        if name in problems:
            groups[name] = {"problem": problems[name].message}
            continue
        try:
            child = root[name]
            if not isinstance(child, zarr.Group):  # an array beside the groups: not segprep's, and not a group
                continue
            groups[name] = group_summary(child)
            if name == "rays" and "masks_source" in groups[name]["arrays"] and "masks" not in problems:
                groups[name]["segments"] = ray_segment_sources(root)
        except Exception as e:  # noqa: BLE001 - a corrupt chunk or metadata file: zarr / numcodecs raise assorted types
            where = Path(str(getattr(root.store, "root", "."))) / name
            raise InputError(where, f"cannot read the group: corrupt or truncated data ({type(e).__name__}: {e})") \
                from None
    scans = root["scans"] if "scans" in groups else None
    extra = {}
    if scans is not None:
        split = scans["split"][...]
        extra = {
            "splits": {s: int(np.count_nonzero(split == s)) for s in sorted(set(split.tolist()))},
            "labeled": int(np.count_nonzero(scans["labeled"][...])),
            "with_labels": int(np.count_nonzero(scans["has_labels"][...])),
        }
    return {"segprep": dict(root.attrs)["segprep"], "groups": groups, **extra}


def format_summary(path: str, summary: dict) -> str:
    """The human-readable report `segprep inspect` prints."""
    meta = summary["segprep"]
    lines = [
        f"store     {path}",
        f"dataset   {meta['dataset']}  version {meta['version'] or '-'}  split {meta['split']}",
        f"layout    schema version {meta['schema_version']}, written by segprep {meta['segprep_version']}",
        f"calib     {', '.join(f'{k}={v}' for k, v in meta['parameters'].items())}",
    ]
    if "splits" in summary:
        per_split = ", ".join(f"{k} {v}" for k, v in summary["splits"].items())
        lines.append(f"scans     {per_split}; with labels {summary['with_labels']}; labeled subset {summary['labeled']}")
    lines.append("groups")
    for name, g in summary["groups"].items():
        if "problem" in g:
            lines.append(f"  {name:<8} unusable: {g['problem']}")
            continue
        pct = 100.0 * g["done"] / g["count"] if g["count"] else 0.0
        lines.append(f"  {name:<8} {g['count']:>8} rows  complete {g['done']}/{g['count']} ({pct:.1f} %)"
                     f"  arrays: {', '.join(g['arrays'])}")
        if "visible_voxels" in g:
            cov = 100.0 * g["covered_voxels"] / max(g["visible_voxels"], 1)
            lines.append(f"  {'':<8} coverage {g['covered_voxels']}/{g['visible_voxels']} visible voxels traversed ({cov:.1f} %)")
        if "segments" in g:
            seg = g["segments"]
            stale = (f", {seg['other_masks']} of other masks (stale: refill them with `segprep rays --segments-only`)"
                     if seg["other_masks"] else "")
            lines.append(f"  {'':<8} segment ids of finished views: {seg['store_masks']} from the store's masks"
                         f"{stale}, {seg['none']} none")
        for k, v in g["attributes"].items():
            lines.append(f"  {'':<8} {k} = {v}")
    return "\n".join(lines)


def verify_store(path: str | Path, root: zarr.Group) -> int:
    """Read every data file of every group (corrupt_files); InputError naming the first corrupt one, and how to
    replace it, else the number of arrays read."""
    from segprep.store.sharded import recompute_hint
    from segprep.store.store import RECALIB

    bad, arrays = [], 0
    for name, group in sorted(root.groups()):
        arrays += len(list(group.array_keys()))
        bad += [(name, f, e) for f, e in corrupt_files(Path(path) / name, group)]
    if bad:
        name, file, problem = bad[0]
        more = f"; {len(bad)} corrupt files in all" if len(bad) > 1 else ""
        fix = RECALIB if name in ("views", "scans") else recompute_hint(name)
        raise InputError(Path(path) / name / file, f"corrupt ({problem}){more}: copy the store again, or {fix}")
    return arrays
