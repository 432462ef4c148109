"""Rendered pixel semantics of a trained run for one view: classes, entropy, refined pseudo-labels.

The run's checkpoint (RUN_DIR/checkpoint.pt, mode nerf or no-sam) holds the NeRF head; the scan of the
view goes through Cylinder3D once, then rays through a regular pixel grid of the whole image (every
`stride`-th pixel centre, segprep.rays.bundle.stride_pixels / stored_rays, from views/K and views/T_lidar_cam
at capture time) are rendered with segprep.nerf.render_rays. Pseudo-labels are the training ones:
mode nerf the confidence sampler over the view's mask segments (segprep.train.pseudo_labels), mode
no-sam each ray's argmax where its entropy is below H_th.

torch is imported inside the functions only.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from segprep.datasets.image_files import read_image
from segprep.errors import InputError
from segprep.labels import CLASSES, IGNORE
from segprep.train.run_dir import CHECKPOINT_NAME, CONFIG_NAME
from segprep.viz.colors import class_palette, colorize_labels, entropy_colors
from segprep.viz.image import blend, boundaries, caption, legend_strip, save_png, tile, upsample_grid
from segprep.store.store import child_groups
from segprep.viz.source import load_scan, open_viz_store, refuse_inside_inputs, resolve_view, view_info

__all__ = ["check_run_dataset", "checkpoint_path", "grid_rays", "load_run_model", "render_figure", "render_panels",
           "render_view", "run_mode"]


def checkpoint_path(run_dir: str | Path) -> Path:
    """RUN_DIR/checkpoint.pt, which holds the NeRF head (model.pt has none); checked before importing torch."""
    if Path(run_dir).is_file():  # the run's model.pt, say
        raise InputError(run_dir, "is a file, not a run directory: rendering needs the NeRF head in the run's "
                                  "checkpoint.pt (the inference model has none); pass the run directory")
    path = Path(run_dir) / CHECKPOINT_NAME
    if not path.is_file():
        raise InputError(run_dir, "no checkpoint.pt in this run directory (train a run first: `segprep train "
                                  "--out RUN_DIR`)")
    return path


def _run_setting(run_dir: str | Path, name: str):
    """Setting `name` of RUN_DIR's config.json (None when there is none, or no such file); no torch needed."""
    import json

    try:
        saved = json.loads((Path(run_dir) / CONFIG_NAME).read_text())
    except (OSError, ValueError):
        return None
    return saved.get(name) if isinstance(saved, dict) else None


def run_mode(run_dir: str | Path) -> str | None:
    """The training mode of RUN_DIR from its config.json (None when there is none); no torch needed."""
    return _run_setting(run_dir, "mode")


def check_run_dataset(run_dir: str | Path, dataset: str, classes_only: bool = False) -> None:
    """InputError when RUN_DIR's config.json says it was trained on another dataset than `dataset` (the store's),
    or, `classes_only` (predictions: semantickitti and scribblekitti share theirs), on other classes; a run
    without one is checked when its model is loaded."""
    trained = _run_setting(run_dir, "dataset")
    if trained is None or trained == dataset or (classes_only and CLASSES.get(trained) == CLASSES[dataset]):
        return
    raise InputError(run_dir, f"the run was trained on {trained}, the store holds {dataset}")


def load_run_model(run_dir: str | Path, device="cpu"):
    """(SegmentationModel with its NeRF head, in eval mode on `device`, TrainConfig) from RUN_DIR/checkpoint.pt.

    InputError when there is no checkpoint, the run has no NeRF head (modes sup-only, perspective) or the
    checkpoint's weights do not fit the model its configuration describes."""
    import torch

    from segprep.model.cylinder3d import load_weights
    from segprep.train.config import TrainConfig
    from segprep.train.device import resolve_backend
    from segprep.train.engine import read_checkpoint
    from segprep.train.model import SegmentationModel, weights_of
    from segprep.voxel_grid import VoxelGrid

    device = torch.device(device)  # (a str too)
    path = checkpoint_path(run_dir)
    assert path.name == CHECKPOINT_NAME
    state = read_checkpoint(path)
    cfg = TrainConfig.from_dict(dict(state["config"]), path)
    if not cfg.has_nerf_head:
        raise InputError(run_dir, f"this run (mode {cfg.mode}) has no NeRF head to render with (modes nerf, no-sam "
                                  "have one)")
    model = SegmentationModel(len(CLASSES[cfg.dataset]), width=cfg.width, grid=VoxelGrid.preset(cfg.dataset),
                              backend=resolve_backend("auto", device), nerf=True, hidden=cfg.nerf_hidden,
                              density_bias=cfg.density_bias)
    if not isinstance(state.get("model"), dict):
        raise InputError(path, "holds no model state (the weights)")
    with weights_of(path):
        load_weights(model, state["model"])
    return model.to(device).eval(), cfg


def grid_rays(K: np.ndarray, T_lidar_cam: np.ndarray, hw: tuple[int, int], stride: int):
    """Rays through every `stride`-th pixel centre of the whole image: (uv (R, 2) float32, origin (3,) float64,
    directions (R, 3) float32, grid shape (h, w)), row-major, exactly as `segprep rays --stride` stores them."""
    from segprep.rays.bundle import stored_rays, stride_grid_shape, stride_pixels

    uv, d = stored_rays(K, T_lidar_cam, hw, stride_pixels(hw, stride))
    return uv, np.asarray(T_lidar_cam, dtype=np.float64)[:3, 3].copy(), d, stride_grid_shape(hw, stride)


def _sample_range(cfg, top) -> tuple[float, float, int]:
    from segprep.rays.bundle import DEFAULT_FAR, DEFAULT_NEAR, DEFAULT_SAMPLES

    params = dict(top["rays"].attrs.get("parameters", {})) if "rays" in child_groups(top) else {}
    near = cfg.near if cfg.near is not None else params.get("near", DEFAULT_NEAR)
    far = cfg.far if cfg.far is not None else params.get("far", DEFAULT_FAR)
    samples = cfg.samples if cfg.samples is not None else params.get("samples", DEFAULT_SAMPLES)
    return float(near), float(far), int(samples)


def render_view(run_dir: str | Path, *, store: str | Path, root: str | Path, dataset: str | None = None,
                version: str | None = None, view: int | None = None, camera: str | None = None,
                scan: int | str | None = None, stride: int = 4, device: str = "auto",
                chunk_rays: int = 2048) -> dict:
    """Render a pixel grid of one view with RUN_DIR's NeRF head. Returns numpy arrays on the (h, w) grid:
    `probs` (h, w, C), `classes` (argmax), `entropy` (nats), `opacity` (Σ weights), `segment` (mask id under each
    grid pixel, 0 = none / no masks), `pseudo` (pseudo-labels, IGNORE = rejected), plus `view`, `stride`, `hw`,
    `mode`, `threshold`, `pseudo_method`, `dataset`."""
    import torch

    from segprep.nerf import VoxelHash, render_rays
    from segprep.rays.bundle import sample_distances, segment_ids
    from segprep.train.device import resolve_device
    from segprep.train.pseudo_labels import entropy, ray_pseudo_labels

    if stride < 1:
        raise InputError(None, f"--stride must be at least 1, got {stride}")
    top = open_viz_store(store, dataset, reads=("masks", "rays"))
    i = resolve_view(top, store, view, camera, scan)
    v = view_info(top, store, i)
    if (stride - 1) // 2 >= min(v.hw):  # the first pixel centre of the grid lies outside the image
        raise InputError(None, f"--stride {stride} leaves no pixel of view {i}'s {v.hw[1]} x {v.hw[0]} image")
    ds = top.attrs["segprep"]["dataset"]
    dev = resolve_device(device)
    model, cfg = load_run_model(run_dir, dev)
    if cfg.dataset != ds:
        raise InputError(run_dir, f"the run was trained on {cfg.dataset}, the store holds {ds}")
    segments = None
    if "masks" in child_groups(top) and bool(top["masks"]["done"][i]):
        from segprep.viz.masks import view_segments

        segments = view_segments(top, store, i, v.hw)
    if cfg.mode == "nerf" and segments is None:
        raise InputError(store, f"no finished masks for view {i}: the confidence sampler of a nerf run needs the "
                                "view's mask segments (run `segprep masks` first)")
    near, far, samples = _sample_range(cfg, top)
    uv, origin, d, shape = grid_rays(v.K, v.T_lidar_cam, v.hw, stride)
    points = load_scan(top, root, v.scan_index, ds, version).points
    t = torch.from_numpy(sample_distances(near, far, samples)).to(dev)
    logits = []
    with torch.no_grad():
        pts = torch.from_numpy(np.ascontiguousarray(points[:, :4], dtype=np.float32)).to(dev)
        vf = model.net([pts])["voxel_features"]
        vhash = VoxelHash(vf, model.grid)
        o = torch.from_numpy(origin).to(dev)
        dirs = torch.from_numpy(np.asarray(d, dtype=np.float64)).to(dev)
        opacity = []
        for p0 in range(0, len(dirs), chunk_rays):
            dd = dirs[p0:p0 + chunk_rays]
            r = render_rays(model.nerf, vf, o.expand(len(dd), 3), dd, torch.zeros(len(dd), dtype=torch.int64,
                                                                                   device=dev),
                            t, grid=model.grid, vhash=vhash)
            logits.append(r.logits.float())
            opacity.append(r.accumulation.float())
        probs = torch.softmax(torch.cat(logits), dim=1)
        h = entropy(probs, cfg.entropy_log_base)
        seg = segment_ids(segments, uv) if segments is not None else np.zeros(len(uv), np.uint16)
        pseudo, _ = ray_pseudo_labels(cfg.mode, probs, torch.zeros(len(uv), dtype=torch.int64, device=dev),
                                      torch.from_numpy(seg.astype(np.int64)).to(dev), cfg.threshold,
                                      log_base=cfg.entropy_log_base)
        method = ("confidence sampler over the view's mask segments" if cfg.mode == "nerf"
                  else "per-ray argmax with entropy < H_th")
        C = probs.shape[1]
        out = {
            "probs": probs.cpu().numpy().reshape(*shape, C),
            "classes": probs.argmax(1).cpu().numpy().astype(np.int64).reshape(shape),
            "entropy": h.cpu().numpy().reshape(shape),
            "opacity": torch.cat(opacity).cpu().numpy().reshape(shape),
            "pseudo": pseudo.cpu().numpy().astype(np.int64).reshape(shape),
        }
    out.update(segment=seg.reshape(shape), view=i, camera=v.camera, stride=int(stride), hw=v.hw, mode=cfg.mode,
               threshold=float(cfg.threshold), log_base=float(cfg.entropy_log_base), pseudo_method=method,
               dataset=ds, segments_map=segments, image=v.image, near=near, far=far, samples=samples)
    return out


def render_figure(out: str | Path, run_dir: str | Path, *, store: str | Path, root: str | Path,
                  dataset: str | None = None, version: str | None = None, view: int | None = None,
                  camera: str | None = None, scan: int | str | None = None, stride: int = 4,
                  device: str = "auto") -> Path:
    """PNG of 2 x 2 panels at the image's size each -- camera image with mask boundaries, rendered pixel
    semantics, their entropy (bright = high, scale 0 .. log C), refined pseudo-labels (black = rejected) --
    and a legend of the classes shown."""
    refuse_inside_inputs(out, root=root, store=store)
    r = render_view(run_dir, store=store, root=root, dataset=dataset, version=version, view=view, camera=camera,
                    scan=scan, stride=stride, device=device)
    img = read_image(Path(root) / r["image"], r["hw"])
    return save_png(out, render_panels(img, r, Path(run_dir).name))


def render_panels(img: np.ndarray, r: dict, name: str = "") -> np.ndarray:
    """The figure of `render_figure` from an (H, W, 3) image and a `render_view` result (pure, no torch)."""
    hw, k, ds = r["hw"], r["stride"], r["dataset"]
    pal = class_palette(ds)
    seg_full = r["segments_map"]
    edges = boundaries(seg_full) if seg_full is not None else np.zeros(hw, bool)
    cam = img.copy()
    cam[edges] = 255
    sem = upsample_grid(colorize_labels(r["classes"], pal), hw, k)
    hmax = math.log(len(pal)) / math.log(r["log_base"])
    ent = upsample_grid(entropy_colors(r["entropy"], hmax), hw, k)
    pseudo = upsample_grid(colorize_labels(r["pseudo"], pal), hw, k)
    pseudo = blend(pseudo, np.full_like(pseudo, 255), 0.5, where=edges)
    kept = float(np.mean(r["pseudo"] != IGNORE))
    panels = [
        caption(cam, f"view {r['view']} {r['camera']}" + (" + mask boundaries" if seg_full is not None else "")),
        caption(sem, f"rendered pixel semantics ({name}, {r['mode']}), every {k} px"),
        caption(ent, f"entropy H of the rendered semantics, 0 .. {hmax:.2f}\n"
                     f"(bright = high; H_th {r['threshold']:.2f}; {100 * np.mean(r['entropy'] < r['threshold']):.0f} "
                     "% of pixels below)"),
        caption(pseudo, f"refined pseudo-labels ({100 * kept:.0f} % labelled, black = rejected)\n{r['pseudo_method']}"),
    ]
    fig = tile([panels[:2], panels[2:]])
    shown = np.unique(np.concatenate([r["classes"].ravel(), r["pseudo"].ravel()]))
    names = CLASSES[ds]
    entries = [(names[c], tuple(pal[c])) for c in shown if 0 <= c < len(names)]
    if np.any(r["pseudo"] == IGNORE):
        from segprep.viz.colors import IGNORE_COLOR

        entries.append(("rejected", IGNORE_COLOR))
    fig = tile([[fig], [legend_strip(fig.shape[1], entries, size=max(11, min(18, hw[0] // 20)))]])
    return fig
