"""`segprep predict`: per-point predictions of a run's inference model, in the dataset's own label format
(layout "dataset") or in the layout the benchmark's evaluation and submission read (layout "challenge").

- nuScenes, "dataset": DIR/lidarseg/<version>/<lidar sample_data token>_lidarseg.bin, uint8 per point
  holding the raw category index (the lidarseg ground-truth format; each training class is written as its
  most common raw member, segprep.labels.TRAIN_TO_RAW: bus -> 16 vehicle.bus.rigid, pedestrian -> 2 adult).
- nuScenes, "challenge": DIR/lidarseg/<split>/<token>_lidarseg.bin, uint8 per point holding the lidarseg
  challenge class index 1..16 (training class + 1; 0 is the challenge's ignore), and
  DIR/<split>/submission.json: what the devkit's eval/lidarseg (validate_submission, LidarSegEval with
  eval_set <split>) reads. Its meta says LiDAR only at test time (the lidar track); `use_external` is true
  for the modes trained with SAM masks (nerf, perspective), whose SAM was trained on external data.
- SemanticKITTI / ScribbleKITTI (both layouts): DIR/sequences/SS/predictions/NNNNNN.label, uint32 per
  point holding the raw label through learning_map_inv (instance bits 0), the semantic-kitti-api
  submission layout.

Every point of every scan of the split gets a prediction (the files have as many entries as the scan
has points); only the LiDAR files are read, never the labels. Files are written atomically (temporary
name, then rename).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from segprep.errors import InputError, write_error
from segprep.labels import train_to_raw
from segprep.atomic_file import atomic_write

__all__ = ["LAYOUTS", "prediction_files", "prediction_path", "predict_run", "refuse_label_targets", "submission_meta",
           "write_prediction"]

LAYOUTS = ("dataset", "challenge")
SAM_MODES = ("nerf", "perspective")  # the modes whose training read SAM masks


def prediction_path(out: Path, dataset: str, scan_id: str, version: str | None, layout: str = "dataset",
                    split: str | None = None) -> Path:
    out = Path(out)
    if dataset == "nuscenes":
        return out / "lidarseg" / str(split if layout == "challenge" else version) / f"{scan_id}_lidarseg.bin"
    seq, frame = scan_id.split("/")
    return out / "sequences" / seq / "predictions" / f"{frame}.label"


def prediction_files(dataset: str, layout: str = "dataset", split: str | None = None) -> str:
    """What predict_run writes (prediction_path), in words, for its summary line."""
    if dataset != "nuscenes":
        return "sequences/SS/predictions/NNNNNN.label (uint32 raw label)"
    if layout == "challenge":
        return f"lidarseg/{split}/<token>_lidarseg.bin (uint8 class 1-16), {split}/submission.json"
    return "lidarseg/<version>/<token>_lidarseg.bin (uint8 raw category)"


def prediction_values(dataset: str, classes: np.ndarray, layout: str = "dataset") -> np.ndarray:
    """(N,) training classes -> the values a prediction file holds, in its dtype."""
    if dataset == "nuscenes" and layout == "challenge":
        return (np.asarray(classes, dtype=np.int64) + 1).astype(np.uint8)
    raw = train_to_raw(dataset, classes)
    return raw.astype(np.uint8) if dataset == "nuscenes" else raw.astype(np.uint32)


def write_prediction(path: Path, dataset: str, classes: np.ndarray, layout: str = "dataset") -> np.ndarray:
    """Write training-class predictions (N,) in `layout`'s values; returns what was written."""
    data = prediction_values(dataset, classes, layout)
    atomic_write(path, data.tobytes(), durable=False)
    return data


def submission_meta(mode: str | None) -> dict:
    """The nuScenes lidarseg submission.json of a model trained in `mode` (LiDAR-only inference)."""
    return {"meta": {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                     "use_external": mode in SAM_MODES}}


def refuse_label_targets(reader, out: Path, layout: str, split: str) -> None:
    """InputError where predictions into `out` would replace the dataset's own labels: nuScenes' layout puts
    them where its ground truth lives (ROOT/lidarseg/<version>/), so --out ROOT is refused, as is any
    prediction file that is a scan's label file. (KITTI's predictions/ beside labels/ is its own convention.)"""
    root = Path(reader.root).resolve()
    if reader.name == "nuscenes" and out.resolve() == root:
        raise InputError(out, "is the dataset root, whose lidarseg/ files are the ground truth the predictions "
                              "would replace; pick another --out")
    for info in reader.scans:
        if info.label is None:
            continue
        path = prediction_path(out, reader.name, info.id, reader.version, layout, split)
        if path.resolve() == (root / info.label).resolve():
            raise InputError(path, "is a label file of the dataset, which the prediction would replace; pick "
                                   "another --out")


def predict_run(run_dir, dataset: str, root, out, version: str | None = None, split: str = "val",
                device: str = "auto", workers: int = 0, backend: str = "auto", progress=lambda it: it,
                layout: str = "dataset") -> dict:
    """Predict every scan of `split` with RUN_DIR's model into `out` in `layout` (LAYOUTS); returns a
    summary."""
    if layout not in LAYOUTS:
        raise InputError(None, f"unknown prediction layout {layout!r} (expected one of {', '.join(LAYOUTS)})")
    if dataset == "nuscenes" and layout == "challenge" and split == "all":
        raise InputError(None, "the challenge layout is per evaluation set: pass --split train, val, test, "
                               "mini_train or mini_val, not all")
    from segprep.datasets import open_dataset
    from segprep.train.evaluate import inference_dataset, inference_setup, predict_scan, scan_loader

    model, meta, dev = inference_setup(run_dir, dataset, device, backend)
    reader = open_dataset(inference_dataset(dataset), root, version=version, split=split, cameras=False)  # LiDAR only
    if dataset == "nuscenes" and layout == "challenge" and reader.version == "v1.0-mini" and split not in ("mini_train", "mini_val"):
        raise InputError(None, f"the challenge layout of v1.0-mini is per mini split: the devkit's {split} set "
                               "names scenes v1.0-mini lacks (pass --split mini_val or mini_train)")
    if not reader.scans:
        raise InputError(root, f"no scans in split {split!r}")
    refuse_label_targets(reader, Path(out), layout, split)
    # the LiDAR files only: predictions need no ground truth (a test split has none, a broken label file is
    # not predict's concern)
    scans = [dataclasses.replace(info, label=None) for info in reader.scans]
    for info in scans:  # file sizes (cheap): a truncated scan is refused before anything is written
        reader.verify(info)
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(out, e, "cannot create the output directory") from None
    t0 = time.perf_counter()
    points = 0
    files = []
    for info, scan in progress(scan_loader(reader, scans, workers)):
        pred = predict_scan(model, scan.points, dev)
        path = prediction_path(out, dataset, info.id, reader.version, layout, split)
        write_prediction(path, dataset, pred, layout)
        files.append(str(path))
        points += len(pred)
    if dataset == "nuscenes" and layout == "challenge":  # last: a folder with it holds every scan's file
        path = out / split / "submission.json"
        atomic_write(path, (json.dumps(submission_meta(meta.get("mode")), indent=2) + "\n").encode())
        files.append(str(path))
    return {"dataset": dataset, "split": split, "version": reader.version, "scans": len(scans), "points": points,
            "out": str(out), "files": files, "seconds": time.perf_counter() - t0}
