"""SAM / HQ-SAM automatic masks from an exported model directory, in onnxruntime.

The official `SamAutomaticMaskGenerator`'s steps and defaults (segment_anything_hq's for HQ: one mask
per point), reordered for speed where the result cannot change:

- prompts go to the decoder `points_per_batch` at a time (one call per batch, not per point);
- the predicted-IoU filter runs on the low-res outputs, so only survivors are upsampled, a few at a
  time (the official upsamples every output of a batch to full resolution first);
- stability, binarisation, boxes and the crop-edge filter run on the full-resolution logits as in
  the official code; masks are then kept cropped to their box, not as run-length codes.

Backends: "numpy" (onnxruntime + numpy + OpenCV; the CPU path) and "torch" (onnxruntime IO binding
into torch tensors, post-processing in torch on the tensors' device; the default with a CUDA or
TensorRT provider when torch is importable). Both call the same functions in `amg.py`.
"""

from __future__ import annotations

import math

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from segprep.errors import InputError
from segprep.masks.amg import (
    batch_slices,
    box_area,
    build_all_layer_point_grids,
    cat,
    generate_crop_boxes,
    is_box_near_crop_edge,
    masks_to_boxes,
    nms,
    paint_order,
    paint_segments,
    point_prompts,
    remove_small_regions_in_box,
    scale_points,
    stability_score,
    threshold_in_box,
    to_numpy,
    uncrop_boxes,
    uncrop_points,
    upsample_logits,
)
from segprep.masks.records import MaskSet, SegmentMap
from segprep.sam.model_dir import load_model_dir, resized_shape


def _index(x, idx: np.ndarray):
    """x[idx] for numpy or torch x with a numpy integer index."""
    if type(x).__module__.startswith("torch"):
        import torch

        return x[torch.as_tensor(idx, dtype=torch.int64, device=x.device)]
    return x[idx]


def _positions(keep) -> np.ndarray:
    """Integer positions of a bool keep vector, or the index vector itself (numpy)."""
    k = to_numpy(keep)
    return np.flatnonzero(k) if k.dtype == bool else k.astype(np.int64)


@dataclass
class Candidates:
    """Masks in flight: each cropped to its box (numpy or torch), plus per-mask arrays."""

    tight: list  # box-sized bool masks
    boxes: object  # (n, 4) int64, inclusive max (backend array)
    iou: object  # (n,) float32 (backend array)
    stability: object  # (n,) float32 (backend array)
    points: np.ndarray  # (n, 2) float64 (x, y)
    crop_boxes: np.ndarray  # (n, 4) int64

    def take(self, keep) -> "Candidates":
        idx = _positions(keep)
        return Candidates([self.tight[i] for i in idx], _index(self.boxes, idx), _index(self.iou, idx),
                          _index(self.stability, idx), self.points[idx], self.crop_boxes[idx])

    @staticmethod
    def cat(parts: list["Candidates"]) -> "Candidates":
        return Candidates([m for p in parts for m in p.tight], cat([p.boxes for p in parts]),
                          cat([p.iou for p in parts]), cat([p.stability for p in parts]),
                          np.concatenate([p.points for p in parts]), np.concatenate([p.crop_boxes for p in parts]))

    def __len__(self) -> int:
        return len(self.tight)


class SamMaskGenerator:
    """Automatic masks of one model directory; `gen(image)` -> SegmentMap, `gen.masks(image)` -> MaskSet.

    Parameters and defaults are the official generator's (output_mode and point_grids aside).
    `backend`: "auto", "numpy" or "torch"; `threads`: onnxruntime intra-op threads;
    `upsample_chunk`: how many masks are upsampled to full resolution at a time (memory bound).
    """

    name = "sam"

    def __init__(self, model_dir: str | Path, provider: str = "auto", points_per_side: int = 32,
                 points_per_batch: int = 64, pred_iou_thresh: float = 0.88, stability_score_thresh: float = 0.95,
                 stability_score_offset: float = 1.0, box_nms_thresh: float = 0.7, crop_n_layers: int = 0,
                 crop_nms_thresh: float = 0.7, crop_overlap_ratio: float = 512 / 1500,
                 crop_n_points_downscale_factor: int = 1, min_mask_region_area: int = 0, *,
                 backend: str = "auto", threads: int | None = None, upsample_chunk: int = 16):
        for name, value, low in [("points_per_side", points_per_side, 1), ("points_per_batch", points_per_batch, 1),
                                 ("crop_n_layers", crop_n_layers, 0), ("min_mask_region_area", min_mask_region_area, 0),
                                 ("crop_n_points_downscale_factor", crop_n_points_downscale_factor, 1)]:
            if int(value) != value or value < low:
                raise InputError(None, f"{name} must be an integer >= {low}, got {value}")
        for name, value, high in [("pred_iou_thresh", pred_iou_thresh, 1.0),
                                  ("stability_score_thresh", stability_score_thresh, 1.0),
                                  ("box_nms_thresh", box_nms_thresh, 1.0), ("crop_nms_thresh", crop_nms_thresh, 1.0),
                                  ("crop_overlap_ratio", crop_overlap_ratio, 1.0),
                                  ("stability_score_offset", stability_score_offset, math.inf)]:
            if not (math.isfinite(float(value)) and 0.0 <= value <= high):  # NaN would pass as "no filter"
                raise InputError(None, f"{name} must be a number in [0, {high:g}], got {value}")
        if int(points_per_side) ** 2 > 65535:  # before its prompt grid is built: at least one mask per prompt
            raise InputError(None, f"points_per_side {points_per_side} gives {int(points_per_side) ** 2} prompts per "
                                   "image, more masks than uint16 segment ids hold (65535): use at most 255")
        if backend not in ("auto", "numpy", "torch"):
            raise InputError(None, f"unknown backend '{backend}' (choose auto, numpy or torch)")
        self.model = load_model_dir(model_dir, provider, threads)
        if backend == "auto":
            backend = "torch" if self.model.on_gpu and _torch_importable() else "numpy"
        self.backend, self.device = backend, ("cuda" if self.model.on_gpu else "cpu")
        self.points_per_batch, self.upsample_chunk = int(points_per_batch), int(upsample_chunk)
        self._buffer = None  # numpy backend: reused full-resolution logits
        self.pred_iou_thresh, self.stability_score_thresh = float(pred_iou_thresh), float(stability_score_thresh)
        self.stability_score_offset = float(stability_score_offset)
        self.box_nms_thresh, self.crop_nms_thresh = float(box_nms_thresh), float(crop_nms_thresh)
        self.crop_n_layers, self.crop_overlap_ratio = int(crop_n_layers), float(crop_overlap_ratio)
        self.min_mask_region_area = int(min_mask_region_area)
        self.point_grids = build_all_layer_point_grids(int(points_per_side), self.crop_n_layers,
                                                       int(crop_n_points_downscale_factor))
        self.parameters = {
            "points_per_side": int(points_per_side), "points_per_batch": self.points_per_batch,
            "pred_iou_thresh": self.pred_iou_thresh, "stability_score_thresh": self.stability_score_thresh,
            "stability_score_offset": self.stability_score_offset, "box_nms_thresh": self.box_nms_thresh,
            "crop_n_layers": self.crop_n_layers, "crop_nms_thresh": self.crop_nms_thresh,
            "crop_overlap_ratio": self.crop_overlap_ratio,
            "crop_n_points_downscale_factor": int(crop_n_points_downscale_factor),
            "min_mask_region_area": self.min_mask_region_area,
            "variant": self.model.variant, "model_type": self.model.model_type,
        }
        self.checksums = dict(self.model.meta["checksums"])
        self.checksums.setdefault("source", self.model.meta.get("source", {}).get("sha256"))
        # at most one mask per prompt (HQ-SAM) or three (SAM's multimask) in each crop; crop layer i has 4^i crops
        per_prompt = 1 if self.model.variant == "hq" else 3
        self.max_masks = per_prompt * sum(4 ** i * len(grid) for i, grid in enumerate(self.point_grids))

    # ------------------------------------------------------------------------------------ public

    def __call__(self, image_rgb: np.ndarray) -> SegmentMap:
        found, timings = self._generate(image_rgb)
        t0 = time.perf_counter()
        tight = [to_numpy(m) for m in found.tight]
        boxes = to_numpy(found.boxes)
        area = np.array([np.count_nonzero(m) for m in tight], np.int64)
        order = paint_order(area)
        segments = paint_segments(image_rgb.shape[:2], [tight[i] for i in order], boxes[order])
        timings["post"] += time.perf_counter() - t0
        return SegmentMap(segments=segments, iou=to_numpy(found.iou)[order].astype(np.float32),
                          stability=to_numpy(found.stability)[order].astype(np.float32), area=area[order],
                          box=boxes[order].astype(np.int32), point=found.points[order].astype(np.float32),
                          timings=timings)

    def masks(self, image_rgb: np.ndarray) -> MaskSet:
        """The final masks, un-painted, in the official generator's output order."""
        found, timings = self._generate(image_rgb)
        h, w = image_rgb.shape[:2]
        boxes = to_numpy(found.boxes)
        masks = np.zeros((len(found), h, w), bool)
        for k, (m, (x0, y0, x1, y1)) in enumerate(zip(found.tight, boxes)):
            masks[k, y0:y1 + 1, x0:x1 + 1] = to_numpy(m)
        return MaskSet(masks=masks, iou=to_numpy(found.iou).astype(np.float32),
                       stability=to_numpy(found.stability).astype(np.float32),
                       area=masks.reshape(len(masks), h * w).sum(1).astype(np.int64), box=boxes.astype(np.int64),
                       point=found.points, crop_box=found.crop_boxes, timings=timings)

    # ---------------------------------------------------------------------------------- pipeline

    def _generate(self, image: np.ndarray) -> tuple[Candidates, dict]:
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
            raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {getattr(image, 'dtype', type(image))} "
                             f"{getattr(image, 'shape', '')}")
        t_start = time.perf_counter()
        timings = {"encoder": 0.0, "decoder": 0.0, "post": 0.0}
        orig_size = image.shape[:2]
        crop_boxes, layers = generate_crop_boxes(orig_size, self.crop_n_layers, self.crop_overlap_ratio)
        found = Candidates.cat([self._process_crop(image, box, layer, orig_size, timings)
                                for box, layer in zip(crop_boxes, layers)])
        if len(crop_boxes) > 1:  # duplicates across crops: prefer masks from smaller crops
            scores = np.float32(1.0) / box_area(found.crop_boxes).astype(np.float32)
            found = found.take(nms(found.boxes, scores, self.crop_nms_thresh))
        if self.min_mask_region_area > 0:
            found = self._remove_small_regions(found, orig_size)
        timings["post"] = time.perf_counter() - t_start - timings["encoder"] - timings["decoder"]
        return found, timings

    def _process_crop(self, image, crop_box, layer, orig_size, timings) -> Candidates:
        x0, y0, x1, y1 = crop_box
        crop = image[y0:y1, x0:x1]
        crop_size = crop.shape[:2]
        t0 = time.perf_counter()
        x, _ = self.model.preprocess(crop)  # preprocessing counts as encoder time
        input_size = resized_shape(*crop_size, self.model.target_length)
        embeddings = self.model.encode_torch(self._tensor(x)) if self.backend == "torch" else self.model.encode(x)
        timings["encoder"] += time.perf_counter() - t0

        points = self.point_grids[layer] * np.array(crop_size, np.float64)[None, ::-1]  # (x, y) in crop pixels
        coords, labels = point_prompts(scale_points(points, crop_size, input_size))
        parts = []
        for sl in batch_slices(len(points), self.points_per_batch):
            t0 = time.perf_counter()
            if self.backend == "torch":
                logits, iou = self.model.decode_torch(embeddings, self._tensor(coords[sl]), self._tensor(labels[sl]))
            else:
                logits, iou = self.model.decode(embeddings, coords[sl], labels[sl])
            timings["decoder"] += time.perf_counter() - t0
            parts.append(self._filter_batch(logits, iou, points[sl], input_size, crop_size, crop_box, orig_size))
        found = Candidates.cat(parts)
        found = found.take(nms(found.boxes, found.iou, self.box_nms_thresh))  # duplicates within the crop
        found.boxes, found.points = uncrop_boxes(found.boxes, crop_box), uncrop_points(found.points, crop_box)
        found.crop_boxes = np.tile(np.asarray(crop_box, np.int64), (len(found), 1))
        return found

    def _filter_batch(self, logits, iou, points, input_size, crop_size, crop_box, orig_size) -> Candidates:
        """One decoder batch -> the masks that pass the IoU, stability and crop-edge filters (crop frame)."""
        k = iou.shape[1]
        logits, iou = logits.reshape(-1, *logits.shape[2:]), iou.reshape(-1)  # point-major, as the official
        points = np.repeat(points, k, axis=0)
        if self.pred_iou_thresh > 0.0:  # before upsampling: the official order of filters, minus the waste
            idx = _positions(iou > self.pred_iou_thresh)
            logits, iou, points = _index(logits, idx), _index(iou, idx), points[idx]
        t, off = self.model.mask_threshold, self.stability_score_offset
        orig_box = [0, 0, orig_size[1], orig_size[0]]
        tight, boxes, stab, kept = [], [], [], []
        if self.backend == "numpy" and (self._buffer is None or self._buffer.size < self.upsample_chunk * crop_size[0]
                                        * crop_size[1]):
            self._buffer = np.empty(self.upsample_chunk * crop_size[0] * crop_size[1], np.float32)
        for sl in batch_slices(len(iou), self.upsample_chunk):
            full = upsample_logits(logits[sl], input_size, crop_size, self.model.target_length,
                                   **({"out": self._buffer} if self.backend == "numpy" else {}))
            if self.backend == "numpy":  # one image-size pass per mask, the rest inside its box
                s, b, crops = threshold_in_box(full, t, off)
            else:
                s = stability_score(full, t, off)
                masks = full > t
                b = masks_to_boxes(masks)
            keep = _positions(s >= self.stability_score_thresh) if self.stability_score_thresh > 0.0 \
                else np.arange(len(s))
            b = _index(b, keep)
            edge = _positions(~is_box_near_crop_edge(b, crop_box, orig_box))
            for i, (bx0, by0, bx1, by1) in zip(keep[edge], to_numpy(b)[edge].tolist()):
                tight.append(crops[i] if self.backend == "numpy" else masks[i, by0:by1 + 1, bx0:bx1 + 1].clone())
            boxes.append(_index(b, edge))
            stab.append(_index(_index(s, keep), edge))
            kept.append(sl.start + keep[edge])
        kept = np.concatenate(kept) if kept else np.zeros(0, np.int64)
        return Candidates(tight, cat(boxes) if boxes else self._zeros((0, 4), "int64"), _index(iou, kept),
                          cat(stab) if stab else self._zeros((0,), "float32"), points[kept],
                          np.zeros((len(kept), 4), np.int64))

    def _remove_small_regions(self, found: Candidates, orig_size) -> Candidates:
        """Fill small holes, then drop small islands (official postprocess_small_regions); re-run NMS
        preferring unchanged masks; changed masks that survive get their new mask and box."""
        if len(found) == 0:
            return found
        h, w = orig_size
        boxes = to_numpy(found.boxes)
        new_masks, new_boxes, scores = [], [], []
        for m, box in zip(found.tight, boxes):
            m, b, changed = remove_small_regions_in_box(to_numpy(m), box, (h, w), self.min_mask_region_area)
            new_masks.append(m)
            new_boxes.append(b)
            scores.append(0.0 if changed else 1.0)
        new_boxes = np.stack(new_boxes)
        keep = nms(new_boxes, np.asarray(scores, np.float32), max(self.box_nms_thresh, self.crop_nms_thresh))
        out = found.take(keep)
        out.tight = [new_masks[i] if scores[i] == 0.0 else to_numpy(found.tight[i]) for i in keep]
        out.boxes = np.where(np.asarray(scores)[keep, None] == 0.0, new_boxes[keep], boxes[keep])
        if self.backend == "torch":
            import torch

            out.boxes = torch.as_tensor(out.boxes, device=found.boxes.device)
        return out

    # ----------------------------------------------------------------------------------- helpers

    def _tensor(self, x: np.ndarray):
        import torch

        return torch.from_numpy(np.ascontiguousarray(x)).to(self.device)

    def _zeros(self, shape, dtype: str):
        if self.backend == "torch":
            import torch

            return torch.zeros(shape, dtype=getattr(torch, dtype), device=self.device)
        return np.zeros(shape, dtype)


def _torch_importable() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True
