"""The training index: which scans of the store train, labeled or not, with their views, and what the mode needs.

`build_index` opens the store and the dataset once, resolves the labeled subset and checks that the store
holds what `cfg.mode` reads (rays, masks, their grid and samples); the DataIndex it returns is what every
DataLoader worker gets.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from segprep.errors import InputError
from segprep.train.config import TrainConfig

__all__ = ["DataIndex", "build_index"]


@dataclass
class DataIndex:
    """What training reads, resolved and checked once in the main process."""

    dataset: str
    root: str
    store: str
    version: str | None
    split: str
    scan_ids: list[str]  # store scan rows -> id
    infos: dict[int, object]  # store scan row -> ScanInfo
    labeled: list[int]  # store scan rows of the labeled subset (train scans with labels)
    unlabeled: list[int]  # store scan rows of the unlabeled pool (the other train scans)
    views_of: dict[int, list[int]]  # store scan row -> its store view rows
    hw: np.ndarray  # (V, 2) per view
    K: np.ndarray  # (V, 3, 3)
    T_lidar_cam: np.ndarray  # (V, 4, 4) camera -> LiDAR of the perspective projection: views/T_lidar_cam, or
    # views/T_lidar_cam_lidar_time with perspective_transform "lidar_time"
    near: float | None = None
    far: float | None = None
    samples: int | None = None
    grid: object = None
    # the dataset reader of the store's scans: loading a scan reads only its files, so the DataLoader workers,
    # and the validation when the store holds its split, use this one
    reader: object = None
    notes: list[str] = field(default_factory=list)  # warnings for the user (rank 0 shows them)


def build_index(cfg: TrainConfig) -> DataIndex:
    """Open the store and the dataset, resolve the labeled subset and check what `cfg.mode` needs.

    Bad input is an InputError: a store of another dataset, a missing rays group (nerf, no-sam) or
    masks group (nerf, perspective), rays or masks not computed for the unlabeled scans, rays whose
    segment ids are not those of the masks (nerf), an empty labeled subset, no unlabeled scans for a
    semi-supervised mode, rays computed on another grid or with other samples than asked, a view whose
    calibration is not a pinhole camera on a rigid rig."""
    from segprep.datasets import open_dataset
    from segprep.datasets.subsets import labeled_ids
    from segprep.store import child_groups, open_store
    from segprep.store.tables import check_root_holds, check_scan, read_scans, read_view_calibration
    from segprep.voxel_grid import VoxelGrid

    store_path = Path(cfg.store)
    top = open_store(store_path, dataset=cfg.dataset,
                     reads=("rays",) * cfg.uses_rays + ("masks",) * cfg.uses_masks)
    meta = dict(top.attrs["segprep"])
    version = meta.get("version")
    if cfg.version is not None and cfg.version != version:  # the scans are the store's
        raise InputError(store_path, f"was made from {version or 'a dataset without versions'}, not --version "
                                     f"{cfg.version}")
    split = meta.get("split", "all")
    # the store's scans, whose files the reader checks below: no process (one per GPU) parses the dataset's
    # index (nuScenes trainval's JSON tables: ~20 s, ~2.3 GiB); the validation takes its split from them too
    # when the store holds it (split all)
    infos = read_scans(top)
    reader = open_dataset(cfg.dataset, cfg.root, version=version, split=split, cameras=False, scans=infos)
    scans = top["scans"]
    ids = [s.id for s in infos]
    splits = [s.split for s in infos]
    has_labels = np.asarray(scans["has_labels"][...], dtype=bool)
    stored_labeled = np.asarray(scans["labeled"][...], dtype=bool)
    train_rows = [r for r, s in enumerate(splits) if s == "train"]
    if not train_rows:
        raise InputError(store_path, f"holds no train scans (its split is {split!r}): training needs a store "
                                     "whose split has train scans (segprep calib --split all, train or mini_train)")
    stored_points = np.asarray(scans["num_points"][...], dtype=np.int64)
    check_root_holds(cfg.root, infos[train_rows[0]])
    for r in train_rows:  # file sizes only (cheap, no image opened): refuse bad scans before training
        check_scan(reader, infos[r], stored_points[r])
    if cfg.labeled_fraction is not None or cfg.labeled_list is not None:
        chosen = labeled_ids([infos[r] for r in train_rows], cfg.labeled_fraction, cfg.split_seed,
                             None if cfg.labeled_list is None else Path(cfg.labeled_list))
        labeled = [r for r in train_rows if ids[r] in chosen]
    else:
        labeled = [r for r in train_rows if stored_labeled[r] and has_labels[r]]
    labeled = [r for r in labeled if infos[r].label is not None]
    if not labeled and cfg.labeled_fraction is not None and (n := sum(infos[r].label is not None
                                                                       for r in train_rows)):  # floor(p * N) = 0
        raise InputError(store_path, f"the labeled subset is empty: --labeled-fraction {cfg.labeled_fraction:g} of "
                                     f"the {n} train scans with labels is floor({cfg.labeled_fraction:g} x {n}) = 0 "
                                     "scans (give a larger fraction)")
    if not labeled and cfg.labeled_list is not None:
        raise InputError(cfg.labeled_list, "the labeled subset is empty: the list names no train scan with labels")
    if not labeled:
        raise InputError(store_path, "the labeled subset is empty: no train scan of the store is labeled "
                                     "(calib --labeled-fraction / --labeled-list, or train --labeled-fraction)")
    lab = set(labeled)
    unlabeled = [r for r in train_rows if r not in lab] if cfg.mode != "sup-only" else []
    if cfg.mode != "sup-only" and not unlabeled:
        raise InputError(store_path, f"mode {cfg.mode} needs unlabeled train scans, but every train scan is in the "
                                     "labeled subset (use a smaller labeled fraction, or mode sup-only)")

    views = top["views"]
    scan_index = np.asarray(views["scan_index"][...], dtype=np.int64)
    by_scan = np.argsort(scan_index, kind="stable")  # view rows per scan, in view order (not a scan x view scan)
    starts = np.searchsorted(scan_index[by_scan], np.arange(len(ids) + 1))
    views_of = {r: by_scan[starts[r]:starts[r + 1]].tolist() for r in train_rows}
    hw = np.asarray(views["hw"][...], dtype=np.int64)
    tname = "T_lidar_cam" if cfg.perspective_transform == "capture_time" else "T_lidar_cam_lidar_time"
    calib = read_view_calibration(top, store_path, names=("K", tname))
    K, T_lidar_cam = calib["K"], calib[tname]
    grid = VoxelGrid.preset(cfg.dataset)
    index = DataIndex(cfg.dataset, str(cfg.root), str(cfg.store), reader.version, split, ids,
                      {r: infos[r] for r in train_rows}, labeled, unlabeled, views_of, hw, K, T_lidar_cam, grid=grid,
                      reader=reader)
    if split == "mini_train" and len(train_rows) < len(ids):
        from segprep.datasets.nuscenes import official_splits

        official = official_splits()
        names = ", ".join(sorted(set(official["mini_train"]) & set(official["val"])))
        index.notes.append(f"{store_path}: {len(ids) - len(train_rows)} of the store's {len(ids)} mini_train scans "
                           f"are of scenes in nuScenes' official val split (of mini_train's scenes, {names} are); "
                           f"segprep keeps the official splits, so training uses the other {len(train_rows)} (and "
                           "--val-split val includes those scenes)")
    uviews = sorted(v for r in unlabeled for v in views_of[r])
    if cfg.mode != "sup-only" and not uviews:
        raise InputError(store_path, "the unlabeled scans have no camera views")
    groups = child_groups(top)

    if cfg.uses_masks:
        from segprep.masks.store import store_masks

        if "masks" not in groups:
            raise InputError(store_path, f"no masks group: mode {cfg.mode} needs the images' segment maps "
                                         "(run `segprep masks` first)")
        masks, source = store_masks(top)
        done = np.asarray(masks["done"][...], dtype=bool)
        todo = [v for v in uviews if not done[v]]
        if todo:
            raise InputError(store_path / "masks", f"masks of {len(todo)} of the unlabeled scans' {len(uviews)} views "
                                                   "are not computed (run `segprep masks --resume`)")
    if cfg.uses_rays:
        from segprep.rays.store import grid_of

        if "rays" not in groups:
            raise InputError(store_path, f"no rays group: mode {cfg.mode} casts the stored camera rays "
                                         "(run `segprep rays` first)")
        rays = top["rays"]
        params = dict(rays.attrs.get("parameters", {}))
        done = np.asarray(rays["done"][...], dtype=bool)
        todo = [v for v in uviews if not done[v]]
        if todo:
            raise InputError(store_path / "rays", f"rays of {len(todo)} of the unlabeled scans' {len(uviews)} views "
                                                  "are not computed (run `segprep rays --resume`)")
        rgrid = grid_of(params)
        if rgrid != grid:
            raise InputError(store_path / "rays", f"rays were computed on grid {rgrid.to_json()}, training uses "
                                                  f"the {cfg.dataset} preset {grid.to_json()}")
        for name in ("near", "far", "samples"):
            want, have = getattr(cfg, name), params.get(name)
            if want is not None and have is not None and float(want) != float(have):
                raise InputError(store_path / "rays", f"rays were computed with {name} {have}, not {want}: "
                                                      "their coverage holds for their own samples only")
        index.near, index.far, index.samples = float(params["near"]), float(params["far"]), int(params["samples"])
        if cfg.mode == "nerf":
            src = np.asarray(rays["masks_source"][...], dtype=np.int64)
            bad = [v for v in uviews if src[v] != source]
            if bad:
                zero = sum(1 for v in bad if src[v] == 0)
                what = "no mask segment ids" if zero else "mask segment ids of other masks than the store's"
                raise InputError(store_path / "rays", f"{len(bad)} views' rays carry {what} (run "
                                                      "`segprep rays --segments-only`)")
    return index
