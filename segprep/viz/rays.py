"""The selected ray pixels of a view over its image, with the share of visible voxels they cover (group `rays`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from segprep.datasets.image_files import read_image
from segprep.errors import InputError
from segprep.viz.image import caption, draw_dots, save_png
from segprep.viz.source import open_viz_store, refuse_inside_inputs, require_group, resolve_view, view_info

__all__ = ["rays_figure", "rays_overlay", "view_rays"]

RAY_COLOR = (255, 235, 0)


def rays_overlay(image: np.ndarray, uv: np.ndarray, dim: float = 0.55, color=RAY_COLOR, radius: int | None = None,
                 outline=(0, 0, 0)) -> np.ndarray:
    """The image darkened by `dim` with one dot per ray at its pixel (floor(u), floor(v)); the dot size grows
    with the image (half-size 1 px up to 900 px height)."""
    h = image.shape[0]
    if radius is None:
        radius = max(1, min(3, h // 300))
    dark = np.round(np.asarray(image, dtype=np.float32) * dim).astype(np.uint8)
    return draw_dots(dark, uv, color, radius=radius, outline=outline)


def view_rays(top, store: str | Path, i: int):
    """RayBundle of view i (segprep.rays.store.load_view_rays); InputError when missing or not computed."""
    from segprep.rays.store import load_view_rays

    rays = require_group(top, store, "rays", "run `segprep rays` first")
    if not bool(rays["done"][i]):
        raise InputError(Path(store) / "rays", f"rays of view {i} have not been computed (run `segprep rays "
                                               "--resume`)")
    return load_view_rays(rays, i), dict(rays.attrs.get("parameters", {}))


def rays_figure(out: str | Path, *, store: str | Path, root: str | Path, dataset: str | None = None,
                view: int | None = None, camera: str | None = None, scan: int | str | None = None) -> Path:
    """PNG at the image's size: the view's stored rays as dots, caption with ray count and voxel coverage."""
    refuse_inside_inputs(out, root=root, store=store)
    top = open_viz_store(store, dataset, reads=("rays",))
    i = resolve_view(top, store, view, camera, scan)
    v = view_info(top, store, i)
    b, params = view_rays(top, store, i)
    img = read_image(Path(root) / v.image, v.hw)
    fig = rays_overlay(img, b.uv)
    share = 100.0 * b.covered / b.visible if b.visible else 100.0
    mode = params.get("mode", "?") + (f" {params['stride']}" if params.get("stride") else "")
    fig = caption(fig, f"view {i} {v.camera}: {len(b)} rays ({mode})\n"
                       f"visible voxels covered: {b.covered}/{b.visible} ({share:.1f} %)")
    return save_png(out, fig)
