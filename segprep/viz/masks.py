"""Masks over the camera image: one colour per segment, segment boundaries drawn (group `masks`).

No torch here: this is the figure of a CPU-only masks job.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from segprep.datasets.image_files import read_image
from segprep.errors import InputError
from segprep.viz.colors import segment_colors
from segprep.viz.image import blend, boundaries, caption, save_png
from segprep.viz.source import open_viz_store, refuse_inside_inputs, require_group, resolve_view, view_info

__all__ = ["masks_figure", "masks_overlay", "view_segments"]


def masks_overlay(image: np.ndarray, segments: np.ndarray, alpha: float = 0.5, boundary_color=(255, 255, 255),
                  boundary_width: int = 1, seed: int = 0) -> np.ndarray:
    """(H, W, 3) image with each segment id > 0 of the (H, W) map tinted in its own colour (alpha) and the
    boundaries between segments (and between a segment and unmasked pixels) drawn in `boundary_color`."""
    seg = np.asarray(segments).astype(np.int64)
    colors = segment_colors(int(seg.max()) if seg.size else 0, seed)[seg]
    out = blend(image, colors, alpha, where=seg > 0)
    out[boundaries(seg, boundary_width)] = np.asarray(boundary_color, dtype=np.uint8)
    return out


def view_segments(top, store: str | Path, i: int, hw: tuple[int, int]) -> np.ndarray:
    """(H, W) uint16 segment map of view i; InputError when the store has no masks or view i's are not done."""
    from segprep.masks.store import read_segments
    from segprep.masks.store import store_masks

    require_group(top, store, "masks", "run `segprep masks` first")
    masks, _ = store_masks(top)
    if not bool(masks["done"][i]):
        raise InputError(Path(store) / "masks", f"masks of view {i} have not been computed (run `segprep masks "
                                                "--resume`)")
    return read_segments(masks, i, hw)


def masks_figure(out: str | Path, *, store: str | Path, root: str | Path, dataset: str | None = None,
                 view: int | None = None, camera: str | None = None, scan: int | str | None = None,
                 alpha: float = 0.5) -> Path:
    """PNG of view's masks over its image, at the image's own size, with a caption (view, camera, segment count)."""
    refuse_inside_inputs(out, root=root, store=store)
    top = open_viz_store(store, dataset, reads=("masks",))
    i = resolve_view(top, store, view, camera, scan)
    v = view_info(top, store, i)
    seg = view_segments(top, store, i, v.hw)
    img = read_image(Path(root) / v.image, v.hw)
    fig = masks_overlay(img, seg, alpha)
    gen = dict(top["masks"].attrs).get("generator", "?")
    n = int(np.count_nonzero(np.bincount(seg.ravel().astype(np.int64))[1:]))
    fig = caption(fig, f"view {i} {v.camera}: {n} {gen} masks")
    return save_png(out, fig)
