"""`segprep predict`: per-point predictions of a run's inference model in the dataset's own label format.

- nuScenes: DIR/lidarseg/<version>/<lidar sample_data token>_lidarseg.bin, uint8 per point holding the
  raw category index (the lidarseg ground-truth format; each training class is written as its most
  common raw member, segprep.labels.TRAIN_TO_RAW: bus -> 16 vehicle.bus.rigid, pedestrian -> 2 adult, ...).
- SemanticKITTI / ScribbleKITTI: DIR/sequences/SS/predictions/NNNNNN.label, uint32 per point holding the
  raw label through learning_map_inv (instance bits 0), the semantic-kitti-api submission layout.

Every point of every scan of the split gets a prediction (the files have as many entries as the scan
has points); only the LiDAR files are read, never the labels. Files are written atomically (temporary
name, then rename).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from segprep.errors import InputError, write_error
from segprep.labels import train_to_raw

__all__ = ["prediction_path", "predict_run", "write_prediction"]


def prediction_path(out: Path, dataset: str, scan_id: str, version: str | None) -> Path:
    out = Path(out)
    if dataset == "nuscenes":
        return out / "lidarseg" / str(version) / f"{scan_id}_lidarseg.bin"
    seq, frame = scan_id.split("/")
    return out / "sequences" / seq / "predictions" / f"{frame}.label"


def write_prediction(path: Path, dataset: str, classes: np.ndarray) -> np.ndarray:
    """Write training-class predictions (N,) as the dataset's raw labels; returns what was written."""
    raw = train_to_raw(dataset, classes)
    data = raw.astype(np.uint8) if dataset == "nuscenes" else raw.astype(np.uint32)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:  # (not ndarray.tofile, whose short writes carry no errno)
            f.write(data.tobytes())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise write_error(path, e) from None
    return data


def predict_run(run_dir, dataset: str, root, out, version: str | None = None, split: str = "val",
                device: str = "auto", workers: int = 0, backend: str = "auto", progress=lambda it: it) -> dict:
    """Predict every scan of `split` with RUN_DIR's model into `out`; returns a summary."""
    from segprep.datasets import open_dataset
    from segprep.train.evaluate import inference_setup, predict_points, scan_loader

    model, meta, dev = inference_setup(run_dir, dataset, device, backend)
    reader = open_dataset(dataset, root, version=version, split=split, cameras=False)  # LiDAR-only inference
    # the LiDAR files only: predictions need no ground truth (a test split has none, a broken label file is
    # not predict's concern)
    scans = [dataclasses.replace(info, label=None) for info in reader.scans]
    if not scans:
        raise InputError(root, f"no scans in split {split!r}")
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
        pred = predict_points(model, scan.points, dev)
        path = prediction_path(out, dataset, info.id, reader.version)
        write_prediction(path, dataset, pred)
        files.append(str(path))
        points += len(pred)
    return {"dataset": dataset, "split": split, "version": reader.version, "scans": len(files), "points": points,
            "out": str(out), "files": files, "seconds": time.perf_counter() - t0}
