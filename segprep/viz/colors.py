"""Colours of the figures: class palettes, segment colours, the error-map colours, an entropy colour map.

Class palettes (RGB uint8, one row per training class of `segprep.labels.CLASSES`):
- nuScenes 16 classes: the lidarseg challenge colours used by mmdetection3d / LaserMix;
- SemanticKITTI / ScribbleKITTI 19 classes: semantic-kitti-api `config/semantic-kitti.yaml` color_map
  (stored there as BGR, converted here).
`IGNORE_COLOR` (black) paints pixels without a class (rejected pseudo-labels), `BEV_IGNORE_COLOR` (light
grey) points without ground truth in the bird's-eye views. The error-map colours are the paper's
(Fig. "Qualitative results"): correct DarkBlueGrey rgb(0.22, 0.30, 0.56), incorrect orange
rgb(0.89, 0.54, 0.17).
"""

from __future__ import annotations

import numpy as np

from segprep.labels import CLASSES, IGNORE

__all__ = ["BEV_IGNORE_COLOR", "CORRECT_COLOR", "IGNORE_COLOR", "INCORRECT_COLOR", "class_palette", "colorize_labels",
           "entropy_colors", "segment_colors"]

IGNORE_COLOR = (0, 0, 0)
BEV_IGNORE_COLOR = (200, 200, 200)  # points without ground truth on the white BEV background
CORRECT_COLOR = (56, 77, 143)
INCORRECT_COLOR = (227, 138, 43)

_NUSCENES_RGB = {
    "barrier": (255, 120, 50), "bicycle": (255, 192, 203), "bus": (255, 255, 0), "car": (0, 150, 245),
    "construction_vehicle": (0, 255, 255), "motorcycle": (255, 127, 0), "pedestrian": (255, 0, 0),
    "traffic_cone": (255, 240, 150), "trailer": (135, 60, 0), "truck": (160, 32, 240),
    "driveable_surface": (255, 0, 255), "other_flat": (139, 137, 137), "sidewalk": (75, 0, 75),
    "terrain": (150, 240, 80), "manmade": (230, 230, 250), "vegetation": (0, 175, 0),
}
_KITTI_RGB = {
    "car": (100, 150, 245), "bicycle": (100, 230, 245), "motorcycle": (30, 60, 150), "truck": (80, 30, 180),
    "other-vehicle": (0, 0, 255), "person": (255, 30, 30), "bicyclist": (255, 40, 200),
    "motorcyclist": (150, 30, 90), "road": (255, 0, 255), "parking": (255, 150, 255), "sidewalk": (75, 0, 75),
    "other-ground": (175, 0, 75), "building": (255, 200, 0), "fence": (255, 120, 50), "vegetation": (0, 175, 0),
    "trunk": (135, 60, 0), "terrain": (150, 240, 80), "pole": (255, 240, 150), "traffic-sign": (255, 0, 0),
}
_PALETTES = {"nuscenes": _NUSCENES_RGB, "semantickitti": _KITTI_RGB, "scribblekitti": _KITTI_RGB}


def class_palette(dataset: str) -> np.ndarray:
    """(C, 3) uint8 RGB colour of each training class of `dataset`, in class-index order."""
    rgb = _PALETTES[dataset]
    return np.array([rgb[c] for c in CLASSES[dataset]], dtype=np.uint8)


def colorize_labels(labels: np.ndarray, palette: np.ndarray, ignore_color=IGNORE_COLOR,
                    ignore_index: int = IGNORE) -> np.ndarray:
    """(...) class indices -> (..., 3) uint8 colours; ignore_index and out-of-range values get ignore_color."""
    labels = np.asarray(labels).astype(np.int64)
    lut = np.concatenate([np.asarray(palette, dtype=np.uint8), np.array([ignore_color], dtype=np.uint8)])
    idx = np.where((labels >= 0) & (labels < len(palette)) & (labels != ignore_index), labels, len(palette))
    return lut[idx]


def segment_colors(count: int, seed: int = 0) -> np.ndarray:
    """(count + 1, 3) uint8 colours for segment ids 0..count: id 0 (no mask) black, the others well-spread hues
    (golden-ratio hue steps, saturation / value varied), the same for the same (count, seed)."""
    k = np.arange(1, count + 1, dtype=np.float64)
    hue = (seed * 0.1234 + k * 0.6180339887498949) % 1.0
    sat = 0.55 + 0.45 * ((k * 0.7548776662466927) % 1.0)
    val = 0.75 + 0.25 * ((k * 0.5698402909980532) % 1.0)
    rgb = _hsv_to_rgb(hue, sat, val)
    return np.concatenate([np.zeros((1, 3), np.uint8), np.round(255 * rgb).astype(np.uint8)])


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectorised HSV -> RGB in [0, 1], (N,) each -> (N, 3)."""
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack([np.stack(c, axis=1) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v),
                                                     (v, p, q))])  # (6, N, 3)
    return table[i, np.arange(len(h))]


def entropy_colors(values: np.ndarray, vmax: float) -> np.ndarray:
    """(...) values in [0, vmax] -> (..., 3) uint8 RGB of OpenCV's 'inferno' map (bright = high, as the paper's
    entropy figure); NaN -> black."""
    import cv2

    v = np.asarray(values, dtype=np.float64)
    u8 = np.round(255 * np.clip(np.nan_to_num(v, nan=0.0) / max(float(vmax), 1e-12), 0, 1)).astype(np.uint8)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_INFERNO)[:, 0, ::-1]
    out = lut[u8]
    out[np.isnan(v)] = 0
    return out
