"""PNG figures of what segprep computes (`segprep viz`), one module per figure kind:

- `masks`: masks over the camera image, one colour per segment, boundaries drawn;
- `rays`: the selected ray pixels of a view over its image and the share of visible voxels covered;
- `render`: for a trained run with a NeRF head, rendered pixel semantics of a view, their entropy and the
  refined pseudo-labels (the paper's entropy and qualitative 2D figures);
- `bev`: bird's-eye-view error maps of a scan, ground truth and correct / incorrect points of up to two
  runs (the paper's qualitative 3D figure);
- `parallax`: the parallax report as a plot (pixel shift per camera).

`colors` holds the class palettes and segment colours, `image` the raster helpers. Only `render` and
`bev` need torch (imported inside them); matplotlib (Agg) is used by `bev` and `parallax` only.
`write_figures` writes every figure the inputs allow (used by `segprep demo`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from segprep.errors import InputError, write_error
from segprep.store.store import child_groups

__all__ = ["default_view", "write_figures"]


def default_view(top) -> int:
    """A view worth showing: the first view whose rays and masks are both done, preferring views of unlabeled
    train scans (what the NeRF self-supervision renders); else the first with either; else 0."""
    groups = child_groups(top)
    n = int(top["views"].attrs["count"])
    rays = np.asarray(top["rays"]["done"][...], bool) if "rays" in groups else np.zeros(n, bool)
    masks = np.asarray(top["masks"]["done"][...], bool) if "masks" in groups else np.zeros(n, bool)
    scans = top["scans"]
    split = np.array([str(x) for x in scans["split"][...].tolist()])
    labeled = np.asarray(scans["labeled"][...], bool)
    si = np.asarray(top["views"]["scan_index"][...], dtype=np.int64)
    unlabeled_train = (split[si] == "train") & ~labeled[si]
    for cand in (rays & masks & unlabeled_train, rays & masks, rays | masks):
        if cand.any():
            return int(np.flatnonzero(cand)[0])
    return 0


def write_figures(out_dir, *, dataset: str, root, store, runs: list, version: str | None = None,
                  view: int | None = None, scan: int | None = None,
                  report: Callable[[Path], None] = lambda path: None) -> list[Path]:
    """Write every figure kind the inputs allow into `out_dir` and return their paths, in this order:

    masks_view<V>.png (the store has masks for the view), rays_view<V>.png (it has rays for the view),
    render_view<V>.png (of the first run that can render the view: mode no-sam, or nerf where the store has the
    view's masks),
    bev_scan<S>.png (ground truth and runs[:2]; the scan needs labels: left out when no scan of the store has
    any), parallax.png (always). `report(path)` is called as each one is written.

    view: the views row (default `default_view`); scan: the store scan row of the BEV figure (default: the first
    labeled val scan). Bad input raises segprep.errors.InputError; before the first figure is written for the
    store, the view and scan, the BEV scan's files and labels, and each run's files and dataset (what a model or
    checkpoint holds, and the image and LiDAR files of the other figures, are read as each figure is drawn)."""
    from segprep.viz.bev import bev_figure, default_bev_scan
    from segprep.viz.masks import masks_figure
    from segprep.viz.parallax import parallax_figure
    from segprep.viz.rays import rays_figure
    from segprep.viz.render import check_run_dataset, checkpoint_path, render_figure, run_mode
    from segprep.viz.source import load_scan, open_viz_store, refuse_inside_inputs, resolve_scan, resolve_view

    from segprep.train.model import inference_model_path

    out_dir = Path(out_dir)
    runs = [Path(r) for r in runs]
    refuse_inside_inputs(out_dir, "--out-dir", root=root, store=store)
    top = open_viz_store(store, dataset, reads=None)  # every input checked before the first figure is written
    ds = top.attrs["segprep"]["dataset"]
    groups = child_groups(top)
    v = default_view(top) if view is None else resolve_view(top, store, view)
    if scan is not None:
        s = resolve_scan(top, store, scan)
        if not bool(top["scans"]["has_labels"][s]):
            raise InputError(store, f"scan {s} has no labels: the error map needs ground truth (another --scan)")
    else:
        s = default_bev_scan(top, store, required=False)
    has_masks = "masks" in groups and bool(top["masks"]["done"][v])
    has_rays = "rays" in groups and bool(top["rays"]["done"][v])
    # the first run that can render the view (nerf casts the view's masks too); its checkpoint checked now
    rendered = next((r for r in runs if (m := run_mode(r)) == "no-sam" or (m == "nerf" and has_masks)), None)
    if rendered is not None:
        checkpoint_path(rendered)
        check_run_dataset(rendered, ds)
    for r in runs[:2] if s is not None else []:  # the BEV's (LiDAR-only predictions)
        inference_model_path(r)
        check_run_dataset(r, ds, classes_only=True)
    if s is not None:  # the root holds the scan (its files, the --version): its read is that of the BEV figure
        load_scan(top, root, s, ds, version)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(out_dir, e, "cannot create the figures directory") from None
    common = dict(store=store, root=root, dataset=dataset)
    paths = []

    def wrote(path: Path) -> None:
        paths.append(path)
        report(path)

    if has_masks:
        wrote(masks_figure(out_dir / f"masks_view{v}.png", view=v, **common))
    if has_rays:
        wrote(rays_figure(out_dir / f"rays_view{v}.png", view=v, **common))
    if rendered is not None:
        wrote(render_figure(out_dir / f"render_view{v}.png", rendered, view=v, version=version, **common))
    if s is not None:
        wrote(bev_figure(out_dir / f"bev_scan{s}.png", runs[:2], scan=s, version=version, **common))
    wrote(parallax_figure(out_dir / "parallax.png", **common))
    return paths
