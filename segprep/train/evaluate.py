"""`segprep eval`: LiDAR-only inference with a run's inference model, per-class IoU and mIoU.

Metric (nuScenes lidarseg's, the devkit's np.nanmean): over all points of the split whose ground truth is a training
class (ignore excluded; the prediction at those points is always one of the classes), a confusion
matrix M[gt, pred]; IoU_c = TP / (TP + FP + FN). A class absent from both the ground truth and the
predictions (TP + FP + FN = 0) has IoU NaN ("null" in the JSON) and is left out of the mean: mIoU is
the mean over the other classes, x 100. semantic-kitti-api counts such a class as IoU 0 instead: the same
mIoU whenever every class occurs in the split, as on the full sequence 08, and a higher one here otherwise.
nuScenes has 16 classes, SemanticKITTI / ScribbleKITTI 19.
ScribbleKITTI's val split is read from the full `labels/` (its reader does so).

Outputs: RUN_DIR/eval_<split>.json (per-class IoU, mIoU, accuracy, point counts, scans, model step, the dataset
root: a later eval of the split on another root replaces it) and RUN_DIR/eval_<split>.npy (the C x C int64 confusion
matrix, rows ground truth, columns prediction); for another model file of the run directory (model_best.pt)
eval_<split>_<its name>.json / .npy.
"""

from __future__ import annotations

import io
import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from segprep import strict_json
from segprep.atomic_file import atomic_write
from segprep.errors import InputError, SegprepWarning
from segprep.labels import CLASSES, IGNORE
from segprep.prefetch import Prefetcher
from segprep.train.run_dir import MODEL_NAME

__all__ = ["confusion_matrix", "evaluate", "format_table", "iou_from_confusion", "iou_summary", "labeled_split",
           "predict_scan", "scan_loader"]


def confusion_matrix(gt: np.ndarray, pred: np.ndarray, num_classes: int, ignore_index: int = IGNORE) -> np.ndarray:
    """(C, C) int64 counts M[gt, pred] over points whose gt is a class (ignore and out-of-range gt skipped)."""
    gt = np.asarray(gt).astype(np.int64).ravel()
    pred = np.asarray(pred).astype(np.int64).ravel()
    if gt.shape != pred.shape:
        raise ValueError(f"{gt.shape[0]} labels but {pred.shape[0]} predictions")
    keep = (gt != ignore_index) & (gt >= 0) & (gt < num_classes)
    if np.any((pred[keep] < 0) | (pred[keep] >= num_classes)):
        raise ValueError("predictions must be class indices in [0, num_classes)")
    return np.bincount(gt[keep] * num_classes + pred[keep], minlength=num_classes ** 2).reshape(num_classes,
                                                                                               num_classes)


def iou_from_confusion(cm: np.ndarray) -> tuple[np.ndarray, float]:
    """(per-class IoU (C,) with NaN where TP + FP + FN = 0, mIoU over the others in %, NaN if none)."""
    cm = np.asarray(cm, dtype=np.float64)
    tp = np.diag(cm)
    denom = cm.sum(0) + cm.sum(1) - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(denom > 0, tp / denom, np.nan)
    valid = ~np.isnan(iou)
    miou = float(100.0 * iou[valid].mean()) if valid.any() else float("nan")
    return iou, miou


def iou_summary(cm: np.ndarray, dataset: str) -> dict:
    """The metrics of a confusion matrix as `eval` reports them: points evaluated, mIoU, accuracy and IoU per
    class in % (None where NaN), and how many classes the mean is over."""
    iou, miou = iou_from_confusion(cm)
    total = int(cm.sum())
    return {"points_evaluated": total, "miou": None if math.isnan(miou) else miou,
            "accuracy": float(100.0 * np.trace(cm) / total) if total else None,
            "iou": {c: (None if math.isnan(v) else float(100.0 * v)) for c, v in zip(CLASSES[dataset], iou)},
            "classes_in_mean": int((~np.isnan(iou)).sum())}


def holds_split(reader, version: str | None, split: str) -> bool:
    """Whether an open reader (training's) holds every scan of `split` of this `version`: opened with that
    split, or with "all" for an official train / val / test split."""
    return reader is not None and version in (None, reader.version) and (
        reader.split == split or (reader.split == "all" and split in ("train", "val", "test")))


def inference_dataset(dataset: str) -> str:
    """The reader LiDAR-only inference (eval, validation, predict) reads `dataset` with: ScribbleKITTI is
    SemanticKITTI's scans, and its full labels/ are the ground truth of every split; the scribbles are training's
    annotation only, and predict needs no scribbles/."""
    return "semantickitti" if dataset == "scribblekitti" else dataset


def labeled_split(dataset: str, root, version: str | None, split: str, reader=None, scans=None):
    """(reader, the split's scans with labels) for LiDAR-only inference; InputError when there are none or
    a scan's LiDAR or label file has the wrong size.

    reader: an open LiDAR-only reader of this dataset and root (training's) to take the scans from when it
    `holds_split`; otherwise one is opened, on `scans` (this function's scans, e.g. as another process
    found them) when given, else on the dataset's index."""
    from segprep.datasets import open_dataset

    dataset = inference_dataset(dataset)
    if not holds_split(reader, version, split) or reader.name != dataset:  # (training's ScribbleKITTI reader)
        reader = open_dataset(dataset, root, version=version, split=split, cameras=False, scans=scans)
    of_split = [s for s in reader.scans if reader.split == split or s.split == split]
    scans = [s for s in of_split if s.label is not None]
    if not of_split:
        raise InputError(root, f"split {split!r} has no scans to evaluate on")
    if not scans:
        raise InputError(root, f"split {split!r} has no labeled scans to evaluate on")
    if len(scans) < len(of_split):  # not silently: the mIoU is of part of the split
        warnings.warn(SegprepWarning(f"{root}: {len(of_split) - len(scans)} of the {len(of_split)} scans of split "
                                     f"{split!r} have no label file; evaluating on the other {len(scans)}"),
                      stacklevel=2)
    for info in scans:  # file sizes only: a short label file is refused before the first scan, not at it
        reader.verify(info)
    return reader, scans


@torch.no_grad()
def predict_scan(model, points: np.ndarray, device: torch.device) -> np.ndarray:
    """(N,) uint8 training-class predictions of one scan's points (N, >= 4) (argmax of the point's voxel logits)."""
    pts = torch.from_numpy(np.ascontiguousarray(points[:, :4], dtype=np.float32)).to(device)
    return model([pts])["point_logits"].argmax(1).to(torch.uint8).cpu().numpy()


def inference_setup(run_dir, dataset: str, device: str = "auto", backend: str = "auto"):
    """(model, meta, device) for `dataset`, refusing a model trained on other classes (InputError naming the file)."""
    from segprep.train.device import resolve_backend, resolve_device
    from segprep.train.model import inference_model_path, load_inference_model

    path = inference_model_path(run_dir)
    dev = resolve_device(device)
    model, meta = load_inference_model(path, dev, resolve_backend(backend, dev))
    want = list(CLASSES[dataset])
    have = meta.get("classes")
    if have is not None and list(have) != want:
        raise InputError(path, f"the model was trained on {meta.get('dataset')} ({len(have)} classes), "
                               f"not on the classes of {dataset} ({len(want)})")
    if model.num_classes != len(want):  # the weights' own head: a file without meta, or meta not of its weights
        raise InputError(path, f"the model's class head has {model.num_classes} classes, {dataset} has {len(want)}")
    return model, meta, dev


def scan_loader(reader, scans, workers: int = 0):
    """Iterate (info, Scan) over `scans` in order; `workers` > 0: that many threads read up to 2 x workers scans
    ahead (segprep.prefetch). A scan that cannot be read raises its InputError when its turn comes."""
    if workers <= 0:
        for info in scans:
            yield info, reader.load(info)
        return
    ahead = Prefetcher(lambda k: reader.load(scans[k]), range(len(scans)), depth=2 * workers, workers=workers)
    try:
        for k, info in enumerate(scans):
            yield info, ahead.get(k)
    finally:
        ahead.close()


def evaluate(run_dir, dataset: str, root, version: str | None = None, split: str = "val", device: str = "auto",
             workers: int = 0, backend: str = "auto", progress=lambda it: it, write: bool = True,
             predictor=None, report=None) -> dict:
    """Evaluate RUN_DIR's model on a split; writes eval_<split>.json / .npy into the run dir (for a model file
    other than model.pt, eval_<split>_<its stem>.* beside it).

    predictor(scan) -> (N,) class indices replaces the model's predictions (tests, other models). report(result),
    before the files are written: a run directory that cannot be written then loses no result."""
    run_dir = Path(run_dir)
    model, meta, dev = inference_setup(run_dir, dataset, device, backend)
    reader, scans = labeled_split(dataset, root, version, split)
    C = len(CLASSES[dataset])
    cm = np.zeros((C, C), dtype=np.int64)
    points = ignored = 0
    t0 = time.perf_counter()
    for _, scan in progress(scan_loader(reader, scans, workers)):
        pred = predict_scan(model, scan.points, dev) if predictor is None else predictor(scan)
        cm += confusion_matrix(scan.labels, pred, C)
        points += len(pred)
        ignored += int(np.sum(scan.labels == IGNORE))
    result = {
        "dataset": dataset, "root": str(Path(root).resolve()), "split": split, "version": reader.version,
        "scans": len(scans), "points": points,
        "points_ignored": ignored, **iou_summary(cm, dataset),
        "note": "IoU in %; a class absent from both ground truth and predictions is null and excluded from the mean",
        "model": {k: meta.get(k) for k in ("dataset", "mode", "step", "epoch", "width")},
        "seconds": time.perf_counter() - t0,
    }
    if report is not None:
        report(result)
    if write:
        base = run_dir if run_dir.is_dir() else run_dir.parent
        # model.pt's (or RUN's) results are eval_<split>.*; another model file's carry its name: eval_val_model_best
        name = f"eval_{split}" + ("" if run_dir.is_dir() or run_dir.name == MODEL_NAME else f"_{run_dir.stem}")

        npy = io.BytesIO()  # through Python's file write: np.save's ndarray.tofile can lose a short write silently
        np.save(npy, cm)
        atomic_write(base / f"{name}.npy", npy.getbuffer())
        atomic_write(base / f"{name}.json", (strict_json.dumps(result, indent=1) + "\n").encode())
        result["files"] = [str(base / f"{name}.json"), str(base / f"{name}.npy")]
    return result


def format_table(result: dict) -> str:
    lines = [f"{result['dataset']} {result['split']}: {result['scans']} scans, {result['points_evaluated']} points "
             f"evaluated ({result['points_ignored']} ignored)", f"{'class':<22} {'IoU %':>7}"]
    for c, v in result["iou"].items():
        lines.append(f"{c:<22} {'n/a' if v is None else f'{v:7.2f}':>7}")
    m = result["miou"]
    lines.append(f"{'mIoU':<22} {'n/a' if m is None else f'{m:7.2f}':>7}  (over {result['classes_in_mean']} classes; "
                 "classes absent from ground truth and prediction excluded)")
    if result.get("accuracy") is not None:
        lines.append(f"{'accuracy':<22} {result['accuracy']:7.2f}")
    return "\n".join(lines)
