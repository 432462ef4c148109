"""SLIC superpixels as a mask generator (the SLidR baseline: scikit-image, n_segments 150, compactness 6, sigma 3).

The interface every generator has: name, parameters, checksums, __call__(image_rgb) -> SegmentMap.
"""

from __future__ import annotations

import time

import numpy as np

from segprep.errors import InputError
from segprep.masks.records import SegmentMap


class SlicMaskGenerator:
    """Superpixels of one image as a SegmentMap: ids by area descending (superpixels do not overlap)."""

    name = "slic"

    def __init__(self, n_segments: int = 150, compactness: float = 6.0, sigma: float = 3.0):
        if int(n_segments) != n_segments or n_segments < 1:
            raise InputError(None, f"n_segments must be an integer >= 1, got {n_segments}")
        if not compactness > 0 or not sigma >= 0:
            raise InputError(None, f"need compactness > 0 and sigma >= 0, got {compactness}, {sigma}")
        self.parameters = {"n_segments": int(n_segments), "compactness": float(compactness), "sigma": float(sigma)}
        self.checksums: dict = {}
        self.max_masks = 4 * int(n_segments)

    def __call__(self, image_rgb: np.ndarray) -> SegmentMap:
        from skimage.segmentation import slic

        t0 = time.perf_counter()
        p = self.parameters
        labels = slic(image_rgb, n_segments=p["n_segments"], compactness=p["compactness"], sigma=p["sigma"],
                      start_label=1, channel_axis=-1)
        h, w = labels.shape
        flat = labels.ravel()
        n = int(flat.max()) + 1
        area = np.bincount(flat, minlength=n)
        present = np.flatnonzero(area[1:]) + 1
        order = present[np.lexsort((present, -area[present]))]  # area descending, then label
        new_id = np.zeros(n, np.uint16)
        new_id[order] = np.arange(1, len(order) + 1, dtype=np.uint16)
        segments = new_id[labels]
        ys, xs = np.divmod(np.arange(h * w), w)
        k = len(order)
        ids = new_id[flat].astype(np.int64)
        x0 = np.full(k + 1, w, np.int64)
        y0 = np.full(k + 1, h, np.int64)
        x1 = np.full(k + 1, -1, np.int64)
        y1 = np.full(k + 1, -1, np.int64)
        np.minimum.at(x0, ids, xs)
        np.minimum.at(y0, ids, ys)
        np.maximum.at(x1, ids, xs)
        np.maximum.at(y1, ids, ys)
        cnt = np.bincount(ids, minlength=k + 1).astype(np.float64)
        cx = np.bincount(ids, weights=xs + 0.5, minlength=k + 1) / np.maximum(cnt, 1)
        cy = np.bincount(ids, weights=ys + 0.5, minlength=k + 1) / np.maximum(cnt, 1)
        nan = np.full(k, np.nan, np.float32)
        return SegmentMap(
            segments=segments, iou=nan, stability=nan.copy(), area=area[order].astype(np.int64),
            box=np.stack([x0, y0, x1, y1], axis=1)[1:].astype(np.int32),
            point=np.stack([cx, cy], axis=1)[1:].astype(np.float32),
            timings={"encoder": 0.0, "decoder": 0.0, "post": time.perf_counter() - t0})
