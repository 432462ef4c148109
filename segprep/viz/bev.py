"""Bird's-eye-view error maps of a scan (the paper's qualitative 3D figure): ground truth coloured by class,
then for each run (at most two) its correct and incorrect points.

Predictions come from each run's inference model (segprep.train.evaluate: inference_setup, predict_scan;
LiDAR only). Points are rasterised top-down with numpy (the highest point of a cell wins), ego at the centre,
the dataset's forward axis up (nuScenes LIDAR_TOP: x right, y forward; KITTI velodyne: x forward, y left);
matplotlib (Agg) draws the axes in metres, titles and legends.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from segprep.errors import InputError
from segprep.labels import CLASSES, IGNORE
from segprep.viz.colors import BEV_IGNORE_COLOR, CORRECT_COLOR, INCORRECT_COLOR, class_palette, colorize_labels
from segprep.viz.image import write_figure
from segprep.viz.source import (
    load_ground_truth_scan, open_viz_store, refuse_inside_inputs, resolve_scan, resolve_view, view_info)

__all__ = ["bev_axes", "bev_figure", "bev_raster", "default_bev_scan", "error_colors", "run_predictions",
           "visible_on_white"]

BACKGROUND = (255, 255, 255)


def bev_axes(points: np.ndarray, dataset: str) -> tuple[np.ndarray, np.ndarray, tuple[str, str]]:
    """(right, up) coordinates in metres of the LiDAR points with the vehicle's forward direction up, and the
    axis labels."""
    p = np.asarray(points, dtype=np.float64)
    if dataset == "nuscenes":  # LIDAR_TOP: x right, y forward
        return p[:, 0], p[:, 1], ("x (m), right", "y (m), forward")
    return -p[:, 1], p[:, 0], ("-y (m), right", "x (m), forward")  # KITTI velodyne: x forward, y left


def bev_raster(right: np.ndarray, up: np.ndarray, z: np.ndarray, colors: np.ndarray, extent: float = 50.0,
               size: int = 600, dot: int = 2, background=BACKGROUND) -> np.ndarray:
    """(size, size, 3) uint8 top view of [-extent, extent]^2 m of points at right, up, z ((N,) each, metres), in
    colors (N, 3) uint8: each point a `dot` x `dot` px square in its colour; where points share a pixel the highest
    (largest z) wins. Image row 0 is up = +extent."""
    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = np.asarray(background, dtype=np.uint8)
    scale = size / (2.0 * extent)
    col = np.floor((np.asarray(right) + extent) * scale).astype(np.int64)
    row = np.floor((extent - np.asarray(up)) * scale).astype(np.int64)
    d = np.arange(dot) - (dot - 1) // 2
    dr, dc = np.meshgrid(d, d, indexing="ij")
    rr = (row[:, None] + dr.ravel()).ravel()
    cc = (col[:, None] + dc.ravel()).ravel()
    zz = np.repeat(np.asarray(z, dtype=np.float64), dot * dot)
    cidx = np.repeat(np.arange(len(row)), dot * dot)
    ok = (rr >= 0) & (rr < size) & (cc >= 0) & (cc < size)
    rr, cc, zz, cidx = rr[ok], cc[ok], zz[ok], cidx[ok]
    pix = rr * size + cc
    order = np.lexsort((zz, pix))  # by pixel, then height: the last of each pixel run is the highest
    pix, cidx = pix[order], cidx[order]
    last = np.ones(len(pix), dtype=bool)
    last[:-1] = pix[1:] != pix[:-1]
    img.reshape(-1, 3)[pix[last]] = np.asarray(colors, dtype=np.uint8)[cidx[last]]
    return img


def visible_on_white(palette: np.ndarray, max_luma: float = 190.0) -> np.ndarray:
    """The palette with colours too light for a white background (luma above `max_luma`, e.g. nuScenes manmade,
    bus, traffic cone) darkened to that luma, hue kept."""
    p = np.asarray(palette, dtype=np.float64)
    luma = p @ np.array([0.299, 0.587, 0.114])
    scale = np.where(luma > max_luma, max_luma / np.maximum(luma, 1e-9), 1.0)
    return np.round(p * scale[:, None]).astype(np.uint8)


def error_colors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: correct points blue, incorrect orange (the paper's colours), points without ground truth
    light grey."""
    gt = np.asarray(gt).astype(np.int64)
    pred = np.asarray(pred).astype(np.int64)
    out = np.where((pred == gt)[:, None], np.array(CORRECT_COLOR, np.uint8), np.array(INCORRECT_COLOR, np.uint8))
    out[gt == IGNORE] = BEV_IGNORE_COLOR
    return out.astype(np.uint8)


def run_predictions(run_dir: str | Path, points: np.ndarray, dataset: str,
                    device: str = "auto") -> tuple[np.ndarray, dict]:
    """((N,) uint8 predictions of RUN_DIR's inference model, its meta)."""
    from segprep.train.evaluate import inference_setup, predict_scan

    model, meta, dev = inference_setup(run_dir, dataset, device)
    return predict_scan(model, points, dev), meta


def bev_figure(out: str | Path, runs: list, *, store: str | Path, root: str | Path, dataset: str | None = None,
               version: str | None = None, scan: int | str | None = None, view: int | None = None,
               extent: float = 50.0, size: int = 600, device: str = "auto", dpi: int = 100) -> Path:
    """PNG: ground truth, then per run (0 to 2 runs) correct / incorrect points, side by side, each panel a
    `size` px square over [-extent, extent]^2 m with axes in metres. The scan is `scan` (row or id), else the
    scan of `view`, else the first labeled val scan (first labeled scan if none)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    runs = list(runs)
    if len(runs) > 2:
        raise InputError(None, f"the BEV figure compares at most two runs, got {len(runs)}")
    if scan is not None and view is not None:
        raise InputError(None, "give either --scan SCAN or --view INDEX (its scan), not both")
    if not 1.0 <= extent < float("inf"):  # also NaN
        raise InputError(None, f"--extent must be a finite half-width of at least 1 m, got {extent}")
    refuse_inside_inputs(out, root=root, store=store)
    top = open_viz_store(store, dataset)
    ds = top.attrs["segprep"]["dataset"]
    if scan is not None:
        k = resolve_scan(top, store, scan)
    elif view is not None:
        k = view_info(top, store, resolve_view(top, store, view)).scan_index
    else:
        k = default_bev_scan(top, store)
    s = load_ground_truth_scan(top, root, k, ds, version)
    if s.labels is None:
        raise InputError(store, f"scan {k} ({s.info.id}) has no labels: the error map needs ground truth")
    right, up, (xl, yl) = bev_axes(s.points[:, :3], ds)
    z = s.points[:, 2]
    pal = visible_on_white(class_palette(ds))
    gt_colors = colorize_labels(s.labels, pal, BEV_IGNORE_COLOR)
    panels = [("ground truth", bev_raster(right, up, z, gt_colors, extent, size))]
    legends = [[Patch(color=np.asarray(pal[c]) / 255, label=CLASSES[ds][c]) for c in np.unique(s.labels)
                if c != IGNORE]]
    valid = s.labels != IGNORE
    for run in runs:
        pred, meta = run_predictions(run, s.points, ds, device)
        acc = 100.0 * float(np.mean(pred[valid] == s.labels[valid])) if valid.any() else float("nan")
        title = f"{Path(run).name} ({meta.get('mode', '?')}, step {meta.get('step', '?')}): {acc:.1f} % correct"
        panels.append((title, bev_raster(right, up, z, error_colors(s.labels, pred), extent, size)))
        legends.append([Patch(color=np.asarray(CORRECT_COLOR) / 255, label="correct"),
                        Patch(color=np.asarray(INCORRECT_COLOR) / 255, label="incorrect"),
                        Patch(color=np.asarray(BEV_IGNORE_COLOR) / 255, label="no ground truth")])
    n = len(panels)
    rows = max(1, -(-max(len(leg) for leg in legends) // 3))  # legend rows below the panels
    map_in, leg_in = size / dpi, 0.2 * rows + 0.1
    fig, axes = plt.subplots(2, n, figsize=((size / dpi + 1.0) * n, map_in + leg_in + 1.3), dpi=dpi, squeeze=False,
                             gridspec_kw={"height_ratios": [map_in, leg_in]})
    for ax, lax, (title, img), leg in zip(axes[0], axes[1], panels, legends):
        ax.imshow(img, extent=(-extent, extent, -extent, extent), interpolation="nearest")
        ax.plot([0], [0], marker="^", color="black", markersize=7)  # ego, heading up
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(xl, fontsize=8)
        ax.set_ylabel(yl, fontsize=8)
        ax.tick_params(labelsize=7)
        lax.axis("off")
        lax.legend(handles=leg, loc="upper center", ncol=3, fontsize=7, frameon=False)
    fig.suptitle(f"scan {k} ({s.info.id}), bird's eye view, ego at the centre", fontsize=10)
    fig.tight_layout()
    try:
        return write_figure(out, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))
    finally:
        plt.close(fig)


def default_bev_scan(top, store, required: bool = True) -> int | None:
    """The first labeled val scan of the store, else its first scan with labels; when none has labels, an
    InputError (`required`) or None."""
    scans = top["scans"]
    has = np.asarray(scans["has_labels"][...], dtype=bool)
    split = np.array([str(x) for x in scans["split"][...].tolist()])
    for cand in (np.flatnonzero(has & (split == "val")), np.flatnonzero(has)):
        if len(cand):
            return int(cand[0])
    if not required:
        return None
    raise InputError(store, "no scan of this store has labels: the error map needs ground truth")
