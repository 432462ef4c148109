"""Pseudo-labels for the unlabeled scans (self-training; computed under no_grad from current predictions).

- `confidence_sampler` (the paper's full method): per (view, SAM segment) fuse the rendered ray
  probabilities into one segment label, keep it if confident, label all the segment's rays with it.
- `no_sam_pseudo_labels` (ablation "No-SAM"): per-ray argmax where the ray's entropy is low.
- `perspective_pseudo_labels` (ablation "Perspective Projection"): segment labels from the vox-head
  predictions of the LiDAR points projecting into each segment, then 3D labels for those points.

Everything is vectorised with unique / bincount / index_add (no Python loop over rays or segments).

Entropy uses the natural logarithm (nats) by default. The paper writes "log" without a base
(eq. 3) and gives H_th = 1.6 (nuScenes, 16 classes) and 1.8 (SemanticKITTI / ScribbleKITTI, 19
classes); no code is public. Natural log is what torch.log and torch.distributions.Categorical.entropy
compute, i.e. what a PyTorch implementation writes by default; pass log_base=2 for bits.

Ties. The segment label is the most frequent ray argmax; a tie between classes goes to the lowest
class index (torch.argmax returns the first maximum). A ray's own argmax ties likewise go to the
lowest class. Segment id 0 means "no mask": those rays get no label (ignore_index) and form no segment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from segprep.labels import IGNORE

__all__ = [
    "ENTROPY_THRESHOLDS",
    "PerspectivePseudoLabels",
    "SegmentPseudoLabels",
    "confidence_sampler",
    "entropy",
    "no_sam_pseudo_labels",
    "perspective_pseudo_labels",
    "ray_pseudo_labels",
]

ENTROPY_THRESHOLDS = {"nuscenes": 1.6, "semantickitti": 1.8, "scribblekitti": 1.8}  # H_th (paper)


def entropy(probs: torch.Tensor, log_base: float = math.e) -> torch.Tensor:
    """(..., C) probabilities -> (...) entropy -Σ p log p (0 log 0 = 0) in base `log_base`."""
    h = -torch.special.xlogy(probs, probs).sum(-1)
    return h if log_base == math.e else h / math.log(log_base)


@dataclass
class SegmentPseudoLabels:
    labels: torch.Tensor  # (P,) int64 per ray: its kept segment's label, else ignore_index
    ray_segment: torch.Tensor  # (P,) int64 row into the segment arrays, -1 for segment id 0
    segment_view: torch.Tensor  # (G,) view of each (view, segment) present among the rays
    segment_id: torch.Tensor  # (G,) its segment id (> 0)
    segment_label: torch.Tensor  # (G,) most frequent ray argmax
    segment_entropy: torch.Tensor  # (G,) H_S
    segment_kept: torch.Tensor  # (G,) bool, H_S < threshold
    segment_rays: torch.Tensor  # (G,) number of rays


def _segments(probs, view, segment, threshold, log_base, ignore_index) -> SegmentPseudoLabels:
    """Core of the confidence sampler on rows of `probs` grouped by (view, segment)."""
    P, C = probs.shape
    dev = probs.device
    view, segment = view.to(torch.int64), segment.to(torch.int64)
    if segment.numel() and int(segment.min()) < 0:
        raise ValueError("segment ids must be >= 0 (0 = no mask)")
    Y = probs.argmax(1)
    rows = torch.nonzero(segment > 0).squeeze(1)
    span = int(segment.max()) + 1 if segment.numel() else 1
    key = view[rows] * span + segment[rows]
    uniq, inv = torch.unique(key, return_inverse=True)
    G = uniq.numel()
    y = Y[rows]
    votes = torch.bincount(inv * C + y, minlength=G * C).view(G, C)
    seg_label = votes.argmax(1)  # ties -> lowest class index
    agree = y == seg_label[inv]
    sums = torch.zeros((G, C), dtype=probs.dtype, device=dev).index_add_(0, inv[agree], probs[rows[agree]])
    count = torch.bincount(inv[agree], minlength=G).to(probs.dtype)  # >= 1: the mode has >= 1 vote
    h = entropy(sums / count.clamp(min=1)[:, None], log_base)
    kept = h < threshold if threshold is not None else torch.ones(G, dtype=torch.bool, device=dev)
    ray_segment = torch.full((P,), -1, dtype=torch.int64, device=dev)
    ray_segment[rows] = inv
    labels = torch.full((P,), ignore_index, dtype=torch.int64, device=dev)
    labels[rows] = torch.where(kept[inv], seg_label[inv], ignore_index)
    return SegmentPseudoLabels(labels, ray_segment, torch.div(uniq, span, rounding_mode="floor"),
                               uniq % span, seg_label, h, kept, torch.bincount(inv, minlength=G))


@torch.no_grad()
def confidence_sampler(probs: torch.Tensor, view: torch.Tensor, segment: torch.Tensor, threshold: float, *,
                       log_base: float = math.e, ignore_index: int = IGNORE) -> SegmentPseudoLabels:
    """The paper's confidence sampler (mode nerf, eq. 3).

    probs (P, C): rendered ray probabilities y_p = softmax(l_p); view (P,) int: the image of each ray
    (any ids, unique per image within the batch); segment (P,) int: the SAM mask id of the ray's pixel
    in that image (0 = no mask). Per (view, segment): label = most frequent argmax over its rays;
    H_S = entropy of the mean probability over the rays whose argmax equals that label; kept if
    H_S < threshold; all rays of a kept segment get its label, all others `ignore_index`."""
    return _segments(probs.detach(), view, segment, threshold, log_base, ignore_index)


@torch.no_grad()
def no_sam_pseudo_labels(probs: torch.Tensor, threshold: float, *, log_base: float = math.e,
                         ignore_index: int = IGNORE) -> torch.Tensor:
    """(P,) int64: each ray's argmax where its entropy is below `threshold`, else ignore_index."""
    probs = probs.detach()
    return torch.where(entropy(probs, log_base) < threshold, probs.argmax(1), ignore_index)


def ray_pseudo_labels(mode: str, probs: torch.Tensor, view: torch.Tensor, segment: torch.Tensor, threshold: float, *,
                      log_base: float = math.e) -> tuple[torch.Tensor, SegmentPseudoLabels | None]:
    """The rays' pseudo-labels (P,) of a rendering mode: `confidence_sampler` for "nerf" (with its segments),
    `no_sam_pseudo_labels` for "no-sam" (None: no segments)."""
    if mode == "nerf":
        pl = confidence_sampler(probs, view, segment, threshold, log_base=log_base)
        return pl.labels, pl
    if mode == "no-sam":
        return no_sam_pseudo_labels(probs, threshold, log_base=log_base), None
    raise ValueError(f"mode {mode!r} renders no rays")


@dataclass
class PerspectivePseudoLabels:
    point_labels: torch.Tensor  # (N,) int64 3D pseudo-label per point, ignore_index if none / conflicting
    segments: SegmentPseudoLabels  # per projection (Q rows) and per (view, segment)


@torch.no_grad()
def perspective_pseudo_labels(point_probs: torch.Tensor, proj_point: torch.Tensor, proj_view: torch.Tensor,
                              proj_segment: torch.Tensor, *, threshold: float | None = None,
                              log_base: float = math.e,
                              ignore_index: int = IGNORE) -> PerspectivePseudoLabels:
    """The Perspective Projection ablation: 3D pseudo-labels from SAM segments via projected points.

    point_probs (N, C): vox-head class probabilities of the N points of the unlabeled scan(s).
    proj_point, proj_view, proj_segment (Q,): one row per projection of a point into an image (a point
    may project into several images, or none): the point's row, the image, and the SAM segment id at
    the projected pixel (0 = no mask). Segment label = most frequent argmax of the vox-head predictions
    of the points projecting into it (the paper's ablation; no entropy filter unless `threshold` is
    given, then the confidence sampler's H_S < threshold). A point's label is its segment's label; a
    point whose labelled projections disagree, or that has none, gets `ignore_index`."""
    N = point_probs.shape[0]
    proj_point = proj_point.to(torch.int64)
    seg = _segments(point_probs.detach()[proj_point], proj_view, proj_segment, threshold, log_base, ignore_index)
    has = seg.labels != ignore_index
    pts, lab = proj_point[has], seg.labels[has]
    dev = point_probs.device
    big = torch.iinfo(torch.int64).max
    lo = torch.full((N,), big, dtype=torch.int64, device=dev).scatter_reduce(0, pts, lab, "amin")
    hi = torch.full((N,), -1, dtype=torch.int64, device=dev).scatter_reduce(0, pts, lab, "amax")
    point_labels = torch.where((lo == hi) & (hi >= 0), hi, ignore_index)
    return PerspectivePseudoLabels(point_labels, seg)
