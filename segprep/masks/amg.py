"""The steps of SAM's automatic mask generator, as small functions over arrays.

Semantics, defaults and tie-breaking follow segment_anything's `SamAutomaticMaskGenerator` and
`utils/amg.py` (identical in segment_anything_hq); the code is ours and vectorised. Functions that run
per image take numpy arrays (CPU backend: numpy + OpenCV only) or torch tensors (device backend) and
return the same kind; nothing here imports torch unless handed a tensor.

Conventions: boxes are XYXY with inclusive max (x0, y0, x1, y1), as `batched_mask_to_box`; points
are (x, y); sizes are (h, w); crop boxes are [x0, y0, x1, y1) with exclusive max.
"""

from __future__ import annotations

import math
from itertools import product
from typing import Iterator

import numpy as np


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def cat(arrays: list):
    """Concatenate along axis 0 (numpy or torch)."""
    if _is_torch(arrays[0]):
        import torch

        return torch.cat(arrays)
    return np.concatenate(arrays)


def to_numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if _is_torch(x) else np.asarray(x)


# ------------------------------------------------------------------------------------ points and crops

def build_point_grid(n_per_side: int) -> np.ndarray:
    """(n^2, 2) points (x, y) in [0, 1]^2: linspace(1/2n, 1 - 1/2n, n) per axis, x fastest."""
    offset = 1 / (2 * n_per_side)
    side = np.linspace(offset, 1 - offset, n_per_side)
    return np.stack(np.meshgrid(side, side), axis=-1).reshape(-1, 2)


def build_all_layer_point_grids(n_per_side: int, n_layers: int, scale_per_layer: int) -> list[np.ndarray]:
    """One grid per crop layer; layer i has int(n / scale^i) points per side."""
    return [build_point_grid(int(n_per_side / scale_per_layer ** i)) for i in range(n_layers + 1)]


def generate_crop_boxes(im_size: tuple[int, int], n_layers: int,
                        overlap_ratio: float) -> tuple[list[list[int]], list[int]]:
    """Crop boxes [x0, y0, x1, y1) and their layer: the whole image, then (2^i)^2 overlapping crops
    for layer i = 1..n_layers (overlap = ratio x short side x 2 / crops per side), x0-major."""
    im_h, im_w = im_size
    short_side = min(im_h, im_w)
    boxes, layers = [[0, 0, im_w, im_h]], [0]

    def crop_len(orig_len: int, n_crops: int, overlap: int) -> int:
        return int(math.ceil((overlap * (n_crops - 1) + orig_len) / n_crops))

    for i_layer in range(n_layers):
        n_crops = 2 ** (i_layer + 1)
        overlap = int(overlap_ratio * short_side * (2 / n_crops))
        crop_w, crop_h = crop_len(im_w, n_crops, overlap), crop_len(im_h, n_crops, overlap)
        x0s = [int((crop_w - overlap) * i) for i in range(n_crops)]
        y0s = [int((crop_h - overlap) * i) for i in range(n_crops)]
        for x0, y0 in product(x0s, y0s):
            boxes.append([x0, y0, min(x0 + crop_w, im_w), min(y0 + crop_h, im_h)])
            layers.append(i_layer + 1)
    return boxes, layers


def scale_points(points: np.ndarray, original_size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """(n, 2) points in an image of `original_size` -> the resized frame, float64 (ResizeLongestSide.apply_coords)."""
    (old_h, old_w), (new_h, new_w) = original_size, new_size
    return np.asarray(points, np.float64) * np.array([new_w / old_w, new_h / old_h])


def point_prompts(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, 2) float64 points in the resized frame -> decoder inputs: coords (B, 2, 2) float32 with the
    padding point (0, 0), labels (B, 2) float32 [1, -1] (what the official prompt encoder builds).

    The official path adds the +0.5 pixel-centre shift in float64 and rounds once to float32; the
    graph adds it in float32. Feeding f32(x + 0.5) - 0.5 (exact in float32 for x in [0, 2^22]) makes
    the graph's x + 0.5 round to the same float32, so prompt embeddings match the official bit for bit.
    """
    p = np.float32(np.asarray(points, np.float64) + 0.5) - np.float32(0.5)
    coords = np.zeros((len(p), 2, 2), np.float32)
    coords[:, 0] = p
    labels = np.tile(np.array([1.0, -1.0], np.float32), (len(p), 1))
    return coords, labels


def batch_slices(n: int, batch_size: int) -> Iterator[slice]:
    for start in range(0, n, batch_size):
        yield slice(start, min(start + batch_size, n))


# ----------------------------------------------------------------------------- logits -> masks, scores

def upsample_logits(low_res, input_size: tuple[int, int], crop_size: tuple[int, int], target_length: int = 1024,
                    out: np.ndarray | None = None):
    """(n, s, s) low-res logits -> (n, h, w) float32 logits at the crop's size (Sam.postprocess_masks):
    bilinear (align_corners=False) to T x T, drop the padding beyond `input_size`, bilinear to `crop_size`.

    Only the low-res rows / columns that reach the unpadded part are upsampled: with the same integer
    factor the upsample of a leading sub-block equals that block of the full upsample.
    numpy: cv2.INTER_LINEAR (the same sampling; within ~5e-4 of torch on the shrinking step, where cv2
    rounds source positions differently); torch: F.interpolate exactly as the official code.
    `out` (numpy only): a float32 buffer of at least n x h x w to reuse (fresh pages cost as much as cv2).
    """
    n, s = low_res.shape[0], low_res.shape[-1]
    (ih, iw), (h, w) = input_size, crop_size
    f = target_length // s
    r, c = min(s, -(-ih // f) + 1), min(s, -(-iw // f) + 1)
    if _is_torch(low_res):
        import torch.nn.functional as F

        up = F.interpolate(low_res[:, None, :r, :c], (f * r, f * c), mode="bilinear", align_corners=False)
        return F.interpolate(up[..., :ih, :iw], (h, w), mode="bilinear", align_corners=False)[:, 0]
    import cv2

    out = np.empty((n, h, w), np.float32) if out is None else out.reshape(-1)[: n * h * w].reshape(n, h, w)
    for k in range(n):  # cv2 takes one 2-D image at a time (at most 128 channels); write in place
        up = cv2.resize(low_res[k, :r, :c], (f * c, f * r), interpolation=cv2.INTER_LINEAR)
        cv2.resize(up[:ih, :iw], (w, h), dst=out[k], interpolation=cv2.INTER_LINEAR)
    return out


def stability_score(logits, mask_threshold: float, offset: float):
    """(n, h, w) logits -> (n,) float32 IoU of the masks thresholded at t + offset and t - offset
    (one lies inside the other: count / count). Empty masks give NaN, which no threshold keeps."""
    n = logits.shape[0]
    flat = logits.reshape(n, -1)
    if _is_torch(logits):
        return (flat > mask_threshold + offset).sum(1).float() / (flat > mask_threshold - offset).sum(1).float()
    # per row: count_nonzero of a whole array is a popcount, with axis= it is a slow sum
    inter = np.array([np.count_nonzero(row > mask_threshold + offset) for row in flat], np.int64)
    union = np.array([np.count_nonzero(row > mask_threshold - offset) for row in flat], np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return inter.astype(np.float32) / union.astype(np.float32)


def threshold_in_box(logits: np.ndarray, mask_threshold: float, offset: float):
    """numpy (n, h, w) logits -> (stability (n,) float32, boxes (n, 4) int64, n tight bool masks): what
    stability_score, masks_to_boxes(logits > t) and the crop of each mask to its box give, bit for bit, with
    one image-size pass per mask. With offset >= 0 the t and t + offset masks lie in the bounding box of the
    t - offset mask, where they are counted; an empty mask gets NaN, box 0 and a (1, 1) False crop."""
    n = logits.shape[0]
    inter, union, boxes, tight = np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros((n, 4), np.int64), []
    for k in range(n):
        outer = logits[k] > mask_threshold - offset
        rows = np.flatnonzero(outer.any(1))
        if len(rows) == 0:
            tight.append(np.zeros((1, 1), bool))
            continue
        y0, y1 = rows[0], rows[-1] + 1
        cols = np.flatnonzero(outer[y0:y1].any(0))
        x0, x1 = cols[0], cols[-1] + 1
        inside = logits[k, y0:y1, x0:x1]
        inter[k], union[k] = np.count_nonzero(inside > mask_threshold + offset), np.count_nonzero(outer[y0:y1, x0:x1])
        mask = inside > mask_threshold
        bx0, by0, bx1, by1 = masks_to_boxes(mask[None])[0]
        tight.append(mask[by0:by1 + 1, bx0:bx1 + 1].copy())
        if mask.any():
            boxes[k] = bx0 + x0, by0 + y0, bx1 + x0, by1 + y0
    with np.errstate(invalid="ignore", divide="ignore"):  # as stability_score, to the NaN's bits
        return inter.astype(np.float32) / union.astype(np.float32), boxes, tight


def masks_to_boxes(masks):
    """(n, h, w) bool -> (n, 4) int64 boxes (x0, y0, x1, y1), inclusive max; empty masks -> 0, 0, 0, 0."""
    n, h, w = masks.shape
    rows, cols = masks.any(2), masks.any(1)  # (n, h), (n, w)
    if _is_torch(masks):
        import torch

        ys, xs = torch.arange(h, device=masks.device), torch.arange(w, device=masks.device)
        boxes = torch.stack([torch.where(cols, xs, w).amin(1), torch.where(rows, ys, h).amin(1),
                             (cols * xs).amax(1), (rows * ys).amax(1)], 1)
        return boxes * rows.any(1, keepdim=True)
    boxes = np.stack([cols.argmax(1), rows.argmax(1), w - 1 - cols[:, ::-1].argmax(1),
                      h - 1 - rows[:, ::-1].argmax(1)], 1).astype(np.int64)
    boxes[~rows.any(1)] = 0
    return boxes


def is_box_near_crop_edge(boxes, crop_box: list[int], orig_box: list[int], atol: float = 20.0):
    """(n, 4) boxes in crop coordinates -> (n,) bool: some side within `atol` of an inner crop edge
    (a crop edge that is not also an image edge): such masks are probably cut by the crop."""
    if _is_torch(boxes):
        import torch

        crop = torch.as_tensor(crop_box, dtype=torch.float32, device=boxes.device)
        orig = torch.as_tensor(orig_box, dtype=torch.float32, device=boxes.device)
    else:
        crop, orig = np.asarray(crop_box, np.float32), np.asarray(orig_box, np.float32)
    b = uncrop_boxes(boxes, crop_box).float() if _is_torch(boxes) else uncrop_boxes(boxes, crop_box).astype(np.float32)
    near_crop = (abs(b - crop[None]) <= atol) & ~(abs(b - orig[None]) <= atol)
    return near_crop.any(1)


def uncrop_boxes(boxes, crop_box: list[int]):
    """Boxes in crop coordinates -> image coordinates."""
    x0, y0 = crop_box[:2]
    return boxes + boxes.new_tensor([x0, y0, x0, y0]) if _is_torch(boxes) else boxes + np.array([x0, y0, x0, y0])


def uncrop_points(points, crop_box: list[int]):
    x0, y0 = crop_box[:2]
    return points + points.new_tensor([x0, y0]) if _is_torch(points) else points + np.array([x0, y0])


# ------------------------------------------------------------------------------------------------ NMS

def box_area(boxes):
    """(n, 4) -> (n,) (x1 - x0) * (y1 - y0), in the boxes' dtype (torchvision's box_area)."""
    return (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])


def box_iou_matrix(boxes):
    """(n, 4) -> (n, n) float32 IoU as torchvision's NMS kernel computes it (areas without +1; 0/0 -> NaN)."""
    if _is_torch(boxes):
        import torch

        b = boxes.float()
        area = box_area(b)
        wh = (torch.minimum(b[:, None, 2:], b[None, :, 2:]) - torch.maximum(b[:, None, :2], b[None, :, :2])).clamp(min=0)
        inter = wh[..., 0] * wh[..., 1]
        return inter / (area[:, None] + area[None, :] - inter)
    b = np.asarray(boxes, np.float32)
    area = box_area(b)
    wh = np.maximum(np.minimum(b[:, None, 2:], b[None, :, 2:]) - np.maximum(b[:, None, :2], b[None, :, :2]), 0)
    inter = wh[..., 0] * wh[..., 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return inter / (area[:, None] + area[None, :] - inter)


def nms(boxes, scores, iou_threshold: float):
    """Greedy NMS -> indices of the kept boxes, by decreasing score (ties: input order, like torchvision's
    stable sort). A box is dropped when its IoU with a kept higher-scored box is > the threshold."""
    tensor = _is_torch(boxes)
    s = to_numpy(scores).astype(np.float32)
    order = np.argsort(-s, kind="stable")
    if tensor:
        import torch

        order_t = torch.as_tensor(order, device=boxes.device)
    over = to_numpy(box_iou_matrix(boxes[order_t] if tensor else boxes[order]) > iou_threshold)
    suppressed = np.zeros(len(order), bool)
    keep = []
    for i in range(len(order)):
        if not suppressed[i]:
            keep.append(i)
            suppressed |= over[i]
    kept = order[keep]
    return torch.as_tensor(kept, dtype=torch.int64, device=boxes.device) if tensor else kept


# ----------------------------------------------------------------------------- small-region clean-up

def remove_small_regions(mask: np.ndarray, area_thresh: float, mode: str) -> tuple[np.ndarray, bool]:
    """Fill holes ('holes') or drop islands ('islands') smaller than `area_thresh` (8-connected);
    islands keep the largest region when all are small. -> (mask, changed)."""
    import cv2

    assert mode in ("holes", "islands")
    holes = mode == "holes"
    _, regions, stats, _ = cv2.connectedComponentsWithStats((holes ^ mask).astype(np.uint8), 8)
    keep = regions_kept(stats[1:, cv2.CC_STAT_AREA], area_thresh, holes)  # label 0: the other side
    return (mask, False) if keep is None else (keep[regions], True)


def regions_kept(sizes: np.ndarray, area_thresh: float, holes: bool) -> np.ndarray | None:
    """(n,) sizes of regions 1..n -> (n + 1,) bool: the labels of the cleaned mask, label 0 the other side;
    None when no region is small. Holes: the mask plus its small holes; islands: every large island, else the
    first largest one (OpenCV's label order)."""
    small = np.flatnonzero(sizes < area_thresh) + 1
    if len(small) == 0:
        return None
    keep = np.zeros(len(sizes) + 1, bool)
    if holes:
        keep[0], keep[small] = True, True
    else:
        keep[1:] = True
        keep[small] = False
        if not keep.any():
            keep[int(np.argmax(sizes)) + 1] = True
    return keep


def remove_small_regions_in_box(tight: np.ndarray, box, image_size: tuple[int, int], area_thresh: float, *,
                                crop: bool = True):
    """remove_small_regions 'holes' then 'islands' of the image-size mask that is `tight` inside `box` (x0, y0,
    x1, y1 inclusive) and background elsewhere -> (tight result, its box, changed), computed on the box padded
    with background. The same result: a mask's regions all lie in its box, and around a box clear of the image
    edges the background is one region that no threshold calls small when the image and the pad are large
    enough. Other boxes are cleaned at image size, and so is a mask whose islands are all small with two or
    more of the largest size: which one is kept follows OpenCV's label order, which the crop changes. `crop`
    False: at image size."""
    import cv2

    h, w = image_size
    x0, y0, x1, y1 = (int(v) for v in box)
    pad = max(1, math.ceil(math.sqrt(area_thresh) / 2))  # the pad's ring alone holds >= 4 pad^2 pixels
    in_box = crop and x0 > 0 and y0 > 0 and x1 < w - 1 and y1 < h - 1 and h * w - tight.size >= area_thresh
    if in_box:
        mask, ox, oy = np.pad(tight, pad), x0 - pad, y0 - pad
    else:
        mask, ox, oy = np.zeros((h, w), bool), 0, 0
        mask[y0:y1 + 1, x0:x1 + 1] = tight
    mask, holes = remove_small_regions(mask, area_thresh, "holes")
    _, regions, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), 8)
    sizes = stats[1:, cv2.CC_STAT_AREA]
    if in_box and len(sizes) > 1 and sizes.max() < area_thresh and np.count_nonzero(sizes == sizes.max()) > 1:
        return remove_small_regions_in_box(tight, box, image_size, area_thresh, crop=False)
    keep = regions_kept(sizes, area_thresh, holes=False)
    if keep is not None:
        mask = keep[regions]
    bx0, by0, bx1, by1 = masks_to_boxes(mask[None])[0]
    return (mask[by0:by1 + 1, bx0:bx1 + 1].copy(), np.array([bx0 + ox, by0 + oy, bx1 + ox, by1 + oy], np.int64),
            holes or keep is not None)


# ------------------------------------------------------------------------------------------- painting

def paint_order(area: np.ndarray) -> np.ndarray:
    """Order to paint masks in: area descending (ties: generator order), so smaller masks end on top."""
    return np.argsort(-np.asarray(area, np.int64), kind="stable")


def paint_segments(shape: tuple[int, int], masks: list[np.ndarray], boxes: np.ndarray) -> np.ndarray:
    """(H, W) uint16 segment ids: masks[k] (the pixels of box k, box-sized) painted as id k + 1 in
    order, later ones over earlier ones; 0 where no mask. Up to 65535 masks."""
    if len(masks) > np.iinfo(np.uint16).max:
        raise ValueError(f"{len(masks)} masks do not fit uint16 segment ids")
    seg = np.zeros(shape, np.uint16)
    for k, (m, (x0, y0, x1, y1)) in enumerate(zip(masks, np.asarray(boxes))):
        seg[y0:y1 + 1, x0:x1 + 1][m] = k + 1
    return seg
