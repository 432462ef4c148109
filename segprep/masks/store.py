"""Group `masks` of a store: one non-overlapping segment map per camera image, plus per-segment records.

Layout (schemas/masks.schema.json): V views, images up to Hmax x Wmax (the largest size in the
views table), at most Kmax segments per view (a hard bound of the generator, attribute `kmax`):

    segments   (V, Hmax, Wmax) uint16   segment id per pixel, 0 = no mask; view i's image occupies
                                        [:H_i, :W_i] (views/hw), the rest stays 0
    iou        (V, Kmax) float32        slot k-1 <-> segment id k; NaN beyond count (and for SLIC)
    stability  (V, Kmax) float32
    area       (V, Kmax) int64          0 beyond count
    box        (V, Kmax, 4) int32       x0, y0, x1, y1 (inclusive); 0 beyond count
    point      (V, Kmax, 2) float32     prompt point (x, y), pixels; NaN beyond count
    count      (V,) int32               K_i, the number of segments of view i
    done       (V,) bool                view i is complete

Sharded per `segprep.store.sharded`: `views_per_shard` views per shard file.
Attributes: count (V), views_per_shard, views_fingerprint, generator, parameters, checksums, kmax.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from segprep.errors import InputError
from segprep.store.sharded import Column, ShardedGroup
from segprep.store.store import child_groups

GROUP = "masks"
MAX_IDS = int(np.iinfo(np.uint16).max)


def mask_bound(generator) -> int:
    """Kmax: the hard upper bound `generator.max_masks` of the number of masks it returns for one image,
    checked against the uint16 segment ids."""
    bound = getattr(generator, "max_masks", None)
    if bound is None:
        raise ValueError(f"generator {generator.name!r} states no max_masks")
    bound = int(bound)
    if not 1 <= bound <= MAX_IDS:
        fewer = {"slic": "use a smaller --slic-n-segments", "sam": "use fewer points or crop layers"}.get(generator.name,
                                                                                                  "ask for fewer")
        raise InputError(None, f"{generator.name} with these parameters can return up to {bound} masks per image; "
                               f"segment ids are uint16, so at most {MAX_IDS} ({fewer})")
    return bound


def masks_source_id(masks) -> int:
    """A positive int64 naming a masks group's content: its generator, parameters, model checksums
    and views. Two masks groups with the same id hold the same masks."""
    a = dict(masks.attrs)
    doc = {k: a.get(k) for k in ("generator", "parameters", "checksums", "views_fingerprint")}
    digest = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).digest()
    return (int.from_bytes(digest[:8], "big") & ((1 << 63) - 1)) | 1


def store_masks(top) -> tuple[object | None, int]:
    """The store's masks group and its source id, or (None, 0) when there is none. `top` is opened with masks in
    `reads`: open_store has checked that they are the masks of this store's views."""
    if "masks" not in child_groups(top):
        return None, 0
    return top["masks"], masks_source_id(top["masks"])


def mask_columns(hmax: int, wmax: int, kmax: int) -> list[Column]:
    nan = float("nan")
    return [
        Column("segments", "uint16", (hmax, wmax), 0),
        Column("iou", "float32", (kmax,), nan),
        Column("stability", "float32", (kmax,), nan),
        Column("area", "int64", (kmax,), 0),
        Column("box", "int32", (kmax, 4), 0),
        Column("point", "float32", (kmax, 2), nan),
        Column("count", "int32", (), 0),
    ]


def mask_attributes(generator, kmax: int) -> dict:
    return {
        "generator": generator.name,
        "parameters": dict(generator.parameters),
        "checksums": dict(generator.checksums),
        "kmax": kmax,
    }


def open_masks(store: str | Path, root, generator, *, mode: str = "create", shard: tuple[int, int] = (0, 1),
               views_per_shard: int | None = None, opened_as: tuple[int, int] | None = None) -> ShardedGroup:
    """The masks group of the (already opened and checked) store `root` at `store`, for writing; `opened_as`: see
    ShardedGroup.open."""
    hw = np.asarray(root["views"]["hw"][...])
    hmax, wmax = (int(x) for x in hw.max(axis=0))
    kmax = mask_bound(generator)
    return ShardedGroup.open(store, GROUP, mask_columns(hmax, wmax, kmax), mask_attributes(generator, kmax),
                             mode=mode, shard=shard, views_per_shard=views_per_shard,
                             opened_as=opened_as)


def pack(seg, hw: tuple[int, int], rows: dict[str, np.ndarray], r: int, kmax: int, where: str) -> int:
    """Copy SegmentMap `seg` of a view of size `hw` into row r of the shard buffers `rows`; its K.

    A map that breaks the generator contract is a bug in the generator: RuntimeError.
    """
    h, w = hw
    segments = np.asarray(seg.segments)
    k = int(np.asarray(seg.area).shape[0])

    def bug(problem: str) -> RuntimeError:
        return RuntimeError(f"mask generator returned a bad segment map for {where}: {problem}")

    if segments.shape != (h, w) or segments.dtype != np.uint16:
        raise bug(f"segments {segments.dtype} {segments.shape}, expected uint16 {(h, w)}")
    if k > kmax:
        raise bug(f"{k} masks, more than the bound kmax={kmax} this generator's parameters allow")
    fields = {"iou": (k,), "stability": (k,), "area": (k,), "box": (k, 4), "point": (k, 2)}
    for name, shape in fields.items():
        if np.asarray(getattr(seg, name)).shape != shape:
            raise bug(f"{name} has shape {np.asarray(getattr(seg, name)).shape}, expected {shape}")
    top = int(segments.max()) if segments.size else 0
    if top > k:
        raise bug(f"segment id {top} painted but only {k} masks listed")
    rows["segments"][r, :h, :w] = segments
    for name in fields:
        rows[name][r, :k] = getattr(seg, name)
    rows["count"][r] = k
    return k


def read_segments(masks, i: int, hw: tuple[int, int]) -> np.ndarray:
    """(H, W) uint16 segment map of view i, cropped to its image size `hw`; a chunk that fails its checksum or
    codec is bad input naming it."""
    segments = masks["segments"]
    try:
        return np.asarray(segments[i, : hw[0], : hw[1]])
    except (ValueError, RuntimeError) as e:
        where = Path(getattr(segments.store, "root", "")) / segments.path
        raise InputError(where, f"cannot read the masks of view {i} (corrupt chunk: {e}); recompute them with "
                                "`segprep masks --overwrite`") from None


def load_view_masks(masks, i: int, hw: tuple[int, int]) -> dict[str, np.ndarray]:
    """View i of a masks group as the SegmentMap fields (segments cropped to the view's size `hw`)."""
    if not bool(masks["done"][i]):
        raise InputError(None, f"masks of view {i} have not been computed")
    k = int(masks["count"][i])
    out = {"segments": read_segments(masks, i, hw)}
    for name in ("iou", "stability", "area", "box", "point"):
        out[name] = masks[name][i, :k]
    return out
