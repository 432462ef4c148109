"""The loss of one training batch per mode, from the model's outputs; what a step logs.

The labeled and unlabeled scans of a batch go through Cylinder3D together (one sparse tensor; the
batch index tells them apart; labeled scans first). Then, per mode:

- L3D_vox (every mode): the vox3D head against the labeled scans' ground truth. With
  vox_loss="voxels" (Cylinder3D's; the default but for ScribbleKITTI) on voxel labels by majority vote of the
  voxel's points (ignore counts as a vote, so a voxel most of whose points are unlabeled is ignored; ties
  go to the lowest class index); with vox_loss="points" on each point's voxel logits.
- L3D_nerf (nerf, no-sam): the NeRF field evaluated at the labeled points (trilinear interpolation of
  the voxel features at each point's clipped position) against their labels, weighted gamma (linear
  per epoch from gamma_start to gamma_end).
- L2D_nerf (nerf, no-sam): the unlabeled views' stored rays rendered through the unlabeled scans'
  voxel features; pseudo-labels under no_grad from those same renderings (current predictions):
  * nerf: the confidence sampler per (view, SAM segment): segment label = most frequent ray argmax,
    kept when the entropy of the mean probability of its agreeing rays is below H_th; all rays of a
    kept segment get its label;
  * no-sam: each ray's own argmax, kept where its entropy is below H_th.
- perspective: no NeRF head. The unlabeled scans' points projected into their views' segment maps;
  segment label = most frequent vox-head argmax of the points projecting into it; each point gets its
  segment's label (ignored when its projections disagree); the term lambda (mu CE + nu Lovasz) of the
  vox3D head on the unlabeled scans against those 3D pseudo-labels (on voxels by majority vote, or
  on points, as vox_loss), logged as "persp3d".
- sup-only: labeled scans only, L = beta L3D_vox.
- lidar2d (not in the paper; config lidar_rays > 0, modes with a NeRF head): rays from each labeled scan's
  LiDAR origin through lidar_rays of its labeled points, rendered with the camera rays and supervised
  with the points' labels (weight lidar_ray_weight): a density signal from the start (README "Experiment").

L = beta L3D_vox + gamma L3D_nerf + lambda L2D_nerf (each term mu CE + nu Lovasz; segprep.train.losses).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from segprep.labels import IGNORE
from segprep.train.config import TrainConfig
from segprep.train.losses import LossConfig, combined_loss, semantic_loss
from segprep.train.pseudo_labels import perspective_pseudo_labels, ray_pseudo_labels


def voxel_majority(voxel_row: torch.Tensor, labels: torch.Tensor, num_voxels: int, num_classes: int,
                   ignore_index: int = IGNORE) -> torch.Tensor:
    """(V,) int64 voxel labels: the most frequent point label per voxel, ignore counting as a vote and winning
    ties, then the lowest class index (as Cylinder3D's nb_process_label: argmax over raw labels, ignore = 0);
    voxels without points get ignore_index."""
    C = num_classes
    votes = torch.where((labels >= 0) & (labels < C), labels + 1, 0).to(torch.int64)  # column 0: ignore
    counts = torch.bincount(voxel_row.to(torch.int64) * (C + 1) + votes, minlength=num_voxels * (C + 1))
    lab = counts.view(num_voxels, C + 1).argmax(1) - 1  # the first of equal counts; empty voxels -> -1
    return torch.where(lab >= 0, lab, ignore_index)


def lidar_rays(batch, t_samples: torch.Tensor):
    """The rays of config `lidar_rays`: from each labeled scan's LiDAR origin through its chosen labeled
    points, kept where the point lies inside the sampled range (t_samples[0], t_samples[-1]).
    Returns origins (L, 3) float64, unit directions (L, 3) float64, batch indices (L,), target labels (L,)."""
    idx = batch.lidar_point
    o = batch.lidar_origin
    v = batch.points[idx, 1:4].double() - o
    r = v.norm(dim=1)
    keep = (r > float(t_samples[0])) & (r < float(t_samples[-1]))
    idx, o, v, r = idx[keep], o[keep], v[keep], r[keep]
    return o, v / r[:, None], batch.points[idx, 0].long(), batch.labels[idx]


@dataclass
class ModelInputs:
    """What a batch gives SegmentationModel.forward besides its points (`kwargs`), and how to read the outputs:
    `nerf_index` (P,) the batch's labeled points (indices) the NeRF head predicts at (L3D_nerf); `camera_rays`
    the number of rays of the store's views, first among those rendered; `lidar` lidar_rays' result (config
    lidar_rays), rendered after them."""

    kwargs: dict
    nerf_index: torch.Tensor | None = None
    camera_rays: int = 0
    lidar: tuple | None = None


@dataclass
class StepResult:
    loss: torch.Tensor
    values: dict = field(default_factory=dict)  # name -> float-able tensor (detached)


def model_inputs(batch, cfg: TrainConfig, t_samples: torch.Tensor) -> ModelInputs:
    """The NeRF head's inputs of a batch (none without a head): its labeled points, its rays."""
    if not cfg.has_nerf_head:
        return ModelInputs({})
    pb = batch.point_batch
    nerf_idx = torch.nonzero((pb < batch.num_labeled) & (batch.labels != IGNORE)).squeeze(1)
    kwargs = dict(nerf_points=batch.points[nerf_idx, 1:4], nerf_batch=pb[nerf_idx])
    ray_origin, ray_direction, ray_batch = batch.ray_origin, batch.ray_direction, batch.ray_batch
    R = ray_origin.shape[0]
    lidar = None
    if cfg.lidar_rays:  # appended after the camera rays, rendered in the same call
        lidar = lidar_rays(batch, t_samples)
        ray_origin, ray_direction = torch.cat([ray_origin, lidar[0]]), torch.cat([ray_direction, lidar[1]])
        ray_batch = torch.cat([ray_batch, lidar[2]])
    if ray_origin.shape[0]:
        kwargs.update(ray_origin=ray_origin, ray_direction=ray_direction, ray_batch=ray_batch)
    return ModelInputs(kwargs, nerf_idx, R, lidar)


def batch_loss(out: dict, batch, inputs: ModelInputs, cfg: TrainConfig, loss_cfg: LossConfig, gamma: float,
               C: int) -> StepResult:
    """The loss of `cfg`'s mode on one batch, from the model's outputs `out` on `inputs`, and what to log.
    C: the number of classes. See the module doc."""
    pb = batch.point_batch
    labeled_pts = pb < batch.num_labeled
    head = cfg.has_nerf_head
    nerf_idx, R, lidar = inputs.nerf_index, inputs.camera_rays, inputs.lidar
    point_logits = out["point_logits"].float()
    vox_logits = out["voxel_logits"].features.float()
    row = out["point_voxel_row"]
    V = vox_logits.shape[0]
    values = {}

    def vox_term(labels):
        if cfg.vox_loss_on == "voxels":
            vl = voxel_majority(row, labels, V, C)
            keep = vl != IGNORE
            return vox_logits[keep], vl[keep]
        keep = labels != IGNORE
        return point_logits[keep], labels[keep]

    vox3d = vox_term(torch.where(labeled_pts, batch.labels, IGNORE))
    nerf3d = nerf2d = None
    ray_logits, ray_accumulation = out.get("ray_logits"), out.get("ray_accumulation")
    if head:
        nerf3d = (out["nerf_point_logits"].float(), batch.labels[nerf_idx])
        if cfg.lidar_rays and ray_logits is not None:
            t = semantic_loss(ray_logits[R:].float(), lidar[3], cfg.mu, cfg.nu)
            lidar_loss = cfg.lidar_ray_weight * t.loss
            values["lidar2d"], values["lidar2d/ce"], values["lidar2d/lovasz"] = (
                t.loss.detach(), t.ce.detach(), t.lovasz.detach())
            acc = ray_accumulation[R:].detach().float()
            values["lidar_opacity"] = acc.mean() if acc.numel() else torch.zeros((), device=acc.device)
            ray_logits, ray_accumulation = (ray_logits[:R], ray_accumulation[:R]) if R else (None, None)
        if ray_logits is not None:
            ray_logits = ray_logits.float()
            with torch.no_grad():
                probs = torch.softmax(ray_logits.detach(), dim=1)
                targets, pl = ray_pseudo_labels(cfg.mode, probs, batch.ray_image, batch.ray_segment, cfg.threshold,
                                                log_base=cfg.entropy_log_base)
                if pl is not None:
                    values["segments"] = torch.tensor(float(pl.segment_id.numel()))
                    values["segments_kept"] = pl.segment_kept.sum().float()
                values["rays"] = torch.tensor(float(targets.numel()))
                values["rays_labeled"] = (targets != IGNORE).float().mean()
                values["ray_opacity"] = ray_accumulation.detach().float().mean()
            nerf2d = (ray_logits, targets)
    lo = combined_loss(loss_cfg, gamma, vox3d=vox3d, nerf3d=nerf3d, nerf2d=nerf2d)
    total = lo.total
    if "lidar2d" in values:
        total = total + lidar_loss
    for name, t in lo.terms.items():
        if name == "vox3d" or (head and name in ("nerf3d", "nerf2d")):
            values[name] = t.detach()
    for name, t in lo.parts.items():
        values[name] = t
    if cfg.mode == "perspective":
        with torch.no_grad():
            probs = torch.softmax(point_logits.detach(), dim=1)
            pp = perspective_pseudo_labels(probs, batch.proj_point, batch.proj_image, batch.proj_segment,
                                           threshold=cfg.threshold if cfg.perspective_entropy_filter else None,
                                           log_base=cfg.entropy_log_base)
            plabels = torch.where(labeled_pts, IGNORE, pp.point_labels)
            unl = (~labeled_pts).float().sum().clamp(min=1)
            values["points_pseudo_labeled"] = (plabels != IGNORE).float().sum() / unl
            values["segments"] = torch.tensor(float(pp.segments.segment_id.numel()))
        logits, labels = vox_term(plabels)
        t = semantic_loss(logits, labels, cfg.mu, cfg.nu)
        total = total + cfg.lam * t.loss
        values["persp3d"] = t.loss.detach()
        values["persp3d/ce"], values["persp3d/lovasz"] = t.ce.detach(), t.lovasz.detach()
    for name in value_names(cfg):  # the same names on every process (DDP all-reduces them)
        values.setdefault(name, torch.zeros(()))
    values["loss"] = total.detach()
    values["points"] = torch.tensor(float(batch.points.shape[0]))
    values["voxels"] = torch.tensor(float(V))
    return StepResult(total, values)


def value_names(cfg: TrainConfig) -> list[str]:
    """The names of the values batch_loss logs in `cfg`'s mode: the same on every process (DDP all-reduces
    them)."""
    names = ["vox3d", "vox3d/ce", "vox3d/lovasz"]
    if cfg.has_nerf_head:
        names += [f"{t}{p}" for t in ("nerf3d", "nerf2d") for p in ("", "/ce", "/lovasz")]
        names += ["rays", "rays_labeled", "ray_opacity"]
    if cfg.lidar_rays:
        names += ["lidar2d", "lidar2d/ce", "lidar2d/lovasz", "lidar_opacity"]
    if cfg.mode == "nerf":
        names += ["segments", "segments_kept"]
    if cfg.mode == "perspective":
        names += ["persp3d", "persp3d/ce", "persp3d/lovasz", "points_pseudo_labeled", "segments"]
    return names
