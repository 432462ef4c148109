"""Losses: cross-entropy + Lovász-softmax per term, and the paper's combined loss (eqs. 4-5).

L = beta L3D_vox + gamma L3D_nerf + lambda L2D_nerf, each term mu CE + nu Lovász, with beta 0.5,
lambda 0.1, nu 1.0, mu 3.0 and gamma decreasing linearly per epoch from 1.0 to 0 (paper,
implementation details).

Lovász-softmax follows bermanmaxim/LovaszSoftmax (`lovasz_softmax_flat`, classes='present'): inputs
are probabilities; for each class present in the labels, errors |fg - p_c| are sorted descending and
dotted with the Lovász gradient of the sorted foreground (1 - cumulative IoU, differenced); the loss
is the mean over present classes and 0 when no valid label is left. Rows are selected with a boolean
mask. All classes are processed at once (one column sort), which is the same computation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from segprep.labels import IGNORE

__all__ = [
    "TERMS",
    "LossConfig",
    "LossOutput",
    "combined_loss",
    "cross_entropy",
    "gamma_schedule",
    "lovasz_grad",
    "lovasz_softmax",
    "semantic_loss",
]

TERMS = ("vox3d", "nerf3d", "nerf2d")  # L3D_vox, L3D_nerf, L2D_nerf


def _zero(like: torch.Tensor) -> torch.Tensor:
    """A 0 that stays in the graph of `like` (backward works and gives zero gradients)."""
    return like.sum() * 0.0


def lovasz_grad(fg_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient of the Lovász extension of the Jaccard loss w.r.t. sorted errors, per column.

    fg_sorted (N, K) or (N,): foreground indicators sorted by decreasing error."""
    gts = fg_sorted.sum(0)
    intersection = gts - fg_sorted.cumsum(0)
    union = gts + (1.0 - fg_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if fg_sorted.shape[0] > 1:
        jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]], dim=0)
    return jaccard


def lovasz_softmax(probs: torch.Tensor, labels: torch.Tensor, ignore_index: int = IGNORE) -> torch.Tensor:
    """Lovász-softmax loss (classes='present') of probabilities (N, C) against labels (N,)."""
    valid = labels != ignore_index
    probs, labels = probs[valid], labels[valid]
    if labels.numel() == 0:
        return _zero(probs)
    C = probs.shape[1]
    if int(labels.min()) < 0 or int(labels.max()) >= C:
        raise ValueError(f"labels must be in [0, {C}) or {ignore_index}")
    fg = F.one_hot(labels.long(), C).to(probs.dtype)
    errors = (fg - probs).abs()
    errors_sorted, perm = torch.sort(errors, dim=0, descending=True)
    fg_sorted = fg.gather(0, perm)
    per_class = (errors_sorted * lovasz_grad(fg_sorted)).sum(0)
    present = fg.sum(0) > 0
    return per_class[present].mean()


def cross_entropy(logits: torch.Tensor, labels: torch.Tensor, ignore_index: int = IGNORE) -> torch.Tensor:
    """Mean cross-entropy over rows whose label is not `ignore_index`; 0 (not NaN) when there are none."""
    if not bool((labels != ignore_index).any()):
        return _zero(logits)
    return F.cross_entropy(logits, labels.long(), ignore_index=ignore_index)


@dataclass
class TermLoss:
    loss: torch.Tensor  # mu CE + nu Lovász
    ce: torch.Tensor
    lovasz: torch.Tensor
    present: bool  # at least one valid label


def semantic_loss(logits: torch.Tensor, labels: torch.Tensor, mu: float = 3.0, nu: float = 1.0,
                  ignore_index: int = IGNORE) -> TermLoss:
    """mu CE(logits) + nu Lovász(softmax(logits)) over the rows with a valid label (eq. 5)."""
    present = bool((labels != ignore_index).any())
    ce = cross_entropy(logits, labels, ignore_index)
    lov = lovasz_softmax(torch.softmax(logits.float() if logits.dtype in (torch.float16, torch.bfloat16)
                                       else logits, dim=1), labels, ignore_index)
    return TermLoss(mu * ce + nu * lov, ce, lov, present)


def gamma_schedule(epoch: float, num_epochs: int, start: float = 1.0, end: float = 0.0) -> float:
    """gamma of epoch `epoch` (0-based): linear from `start` at the first epoch to `end` at the last,
    start + (end - start) * epoch / (num_epochs - 1), clamped to the epoch range; `start` if
    num_epochs == 1. Pass an integer epoch for the paper's per-epoch steps (a fractional epoch
    interpolates, for per-iteration schedules)."""
    if num_epochs < 1:
        raise ValueError("num_epochs must be >= 1")
    if num_epochs == 1:
        return float(start)
    f = min(max(float(epoch) / (num_epochs - 1), 0.0), 1.0)
    return float(start + (end - start) * f)


@dataclass(frozen=True)
class LossConfig:
    """Weights of eq. (4)-(5); defaults are the paper's."""

    beta: float = 0.5  # L3D_vox
    lam: float = 0.1  # L2D_nerf (lambda)
    mu: float = 3.0  # cross-entropy within each term
    nu: float = 1.0  # Lovász within each term
    gamma_start: float = 1.0  # L3D_nerf weight at the first epoch ...
    gamma_end: float = 0.0  # ... and at the last
    ignore_index: int = IGNORE

    def gamma(self, epoch: float, num_epochs: int) -> float:
        return gamma_schedule(epoch, num_epochs, self.gamma_start, self.gamma_end)


@dataclass
class LossOutput:
    total: torch.Tensor
    terms: dict[str, torch.Tensor]  # each term's mu CE + nu Lovász (0 when absent)
    weights: dict[str, float]  # beta, gamma, lambda as applied
    present: dict[str, bool]  # the term had at least one valid label in this batch
    parts: dict[str, torch.Tensor] = field(default_factory=dict)  # "<term>/ce", "<term>/lovasz" (detached, for logs)


def combined_loss(cfg: LossConfig, gamma: float, *,
                  vox3d: tuple[torch.Tensor, torch.Tensor] | None = None,
                  nerf3d: tuple[torch.Tensor, torch.Tensor] | None = None,
                  nerf2d: tuple[torch.Tensor, torch.Tensor] | None = None) -> LossOutput:
    """L = beta L3D_vox + gamma L3D_nerf + lambda L2D_nerf.

    Each argument is (logits (N, C), labels (N,)) or None: vox3d the vox head on labeled points (or
    voxels), nerf3d the NeRF field at labeled points (`predict_points`), nerf2d the rendered ray
    logits against the pixel pseudo-labels. A term that is None or has no valid label is 0 (not
    NaN), reported in `present`, and keeps `total` differentiable."""
    weights = {"vox3d": cfg.beta, "nerf3d": float(gamma), "nerf2d": cfg.lam}
    given = {"vox3d": vox3d, "nerf3d": nerf3d, "nerf2d": nerf2d}
    device = next((a[0].device for a in given.values() if a is not None), torch.device("cpu"))
    terms, present, parts = {}, {}, {}
    total = None
    for name in TERMS:
        arg = given[name]
        if arg is None:  # on the batch's device, so that logging / all-reduce treat every term alike
            terms[name], present[name] = torch.zeros((), device=device), False
            continue
        t = semantic_loss(arg[0], arg[1], cfg.mu, cfg.nu, cfg.ignore_index)
        terms[name], present[name] = t.loss, t.present
        parts[f"{name}/ce"], parts[f"{name}/lovasz"] = t.ce.detach(), t.lovasz.detach()
        contrib = weights[name] * t.loss
        total = contrib if total is None else total + contrib
    if total is None:
        total = torch.zeros((), device=device)
    return LossOutput(total, terms, weights, present, parts)
