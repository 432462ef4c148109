"""Cylinder3D (Zhu et al., "Cylindrical and Asymmetrical 3D Convolution Networks for LiDAR-based
Perception", TPAMI 2021), the backbone and vox3D head of the paper (its section III).

Structure and parameter names follow the official xinge008/Cylinder3D (`cylinder_fea_generator.py`,
`segmentator_3d_asymm_spconv.py`, spconv 2.x version), so its checkpoints' keys and shapes match:

- point branch `cylinder_3d_generator`: BN(9) -> Linear 64 -> BN -> ReLU -> 128 -> BN -> ReLU -> 256
  -> BN -> ReLU -> 256 (`PPmodel`), max-pooled per voxel, then Linear 256 -> 16 + ReLU
  (`fea_compression`);
- asymmetric sparse U-Net `cylinder_3d_spconv_seg` of init width C: ResContextBlock 16 -> C, ResBlocks
  C -> 2C -> 4C (pooling stride 2 on all axes) -> 8C -> 16C (stride (2, 2, 1)), UpBlocks
  16C -> 16C -> 8C -> 4C -> 2C (inverse convs + skips), ReconBlock with sigmoid gates, concat -> 4C
  voxel features, `logits` SubMConv3d 4C -> num_classes (the vox3D head, with bias).
  Activation order LeakyReLU then BN (BN then sigmoid in the ReconBlock), as the official code.

Deliberate differences from the official code:
- The official spconv-2 ResContextBlock computes `bn1` into a misspelt variable (`reaA`) and drops it;
  the spconv-1 original applies it. segprep applies it (the intended block; same parameters).
- Points are not shuffled before pooling (max pooling does not depend on order).
- phi == pi exactly goes to bin 0 (segprep.voxel_grid wraps phi; Cylinder3D clips it into bin 179).
- Outputs are sparse (voxel logits at the active voxels, read back per point) instead of a dense
  (B, C, 240, 180, 20) tensor.
The convolutions do not wrap phi (neither do Cylinder3D's: spconv has no periodic padding).
Checkpoints trained on spconv 1.x (the original release, whose submanifold convs of different kernels
share one indice_key) load, but were trained on other convolutions: spconv 1.x reuses the key's first
index pairs without checking the kernel, so e.g. a (3, 1, 3) conv ran the (1, 3, 3) neighbourhood
(spconv's author in xinge008/Cylinder3D#102). Each conv here has its own key, as spconv 2.x requires.

Checked once against the official Asymm_3d_spconv run through spconv 2.3.8 on the CPU (one thread,
eval mode, that block's bn1 set to the identity): identical state-dict keys and shapes, and bitwise
identical voxel logits at widths 8 and 32 on two synthetic scans.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from segprep.model.sparse import SparseTensor, decode_key, linear_key, make_backend
from segprep.voxel_grid import VoxelGrid, cartesian_to_cylindrical

__all__ = ["Cylinder3D", "WeightsMismatch", "load_weights", "point_features"]

FEATURE_DIM = 9  # offset to voxel centre (3), (rho, phi, z) (3), x, y, intensity
POINT_DIM = 256
COMPRESSED_DIM = 16


def point_features(points: torch.Tensor | np.ndarray, grid: VoxelGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Cylinder3D's per-point input features and voxel indices.

    points: (N, >= 4) x, y, z, intensity (LiDAR frame). Returns ((N, 9) float32 features
    [rho - c_rho, phi - c_phi, z - c_z, rho, phi, z, x, y, intensity], (N, 3) int64 voxel indices),
    on the device of `points`; c is the voxel centre. Computed in float64 by segprep.voxel_grid."""
    device = points.device if isinstance(points, torch.Tensor) else torch.device("cpu")
    p = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
    p = p.astype(np.float64, copy=False)
    cyl = cartesian_to_cylindrical(p[:, :3])
    cyl[:, 1] = grid.wrap_phi(cyl[:, 1])
    idx = grid.voxel_index(cyl)
    feats = np.concatenate([cyl - grid.voxel_centre(idx), cyl, p[:, :2], p[:, 3:4]], axis=1)
    return (torch.from_numpy(feats.astype(np.float32)).to(device), torch.from_numpy(idx).to(device))


class PointEncoder(nn.Module):
    """Point MLP, max pooling per voxel and feature compression (official `cylinder_fea`)."""

    def __init__(self, in_dim: int = FEATURE_DIM, out_dim: int = POINT_DIM, compressed: int = COMPRESSED_DIM):
        super().__init__()
        self.PPmodel = nn.Sequential(
            nn.BatchNorm1d(in_dim),
            nn.Linear(in_dim, 64), nn.BatchNorm1d(64), nn.ReLU(),
            nn.Linear(64, 128), nn.BatchNorm1d(128), nn.ReLU(),
            nn.Linear(128, 256), nn.BatchNorm1d(256), nn.ReLU(),
            nn.Linear(256, out_dim),
        )
        self.fea_compression = nn.Sequential(nn.Linear(out_dim, compressed), nn.ReLU())

    def forward(self, feats: torch.Tensor, voxel_of_point: torch.Tensor, num_voxels: int) -> torch.Tensor:
        """(N, 9) point features, (N,) voxel row of each point -> (V, 16) voxel features."""
        f = self.PPmodel(feats)
        pooled = f.new_zeros(num_voxels, f.shape[1]).scatter_reduce(
            0, voxel_of_point[:, None].expand_as(f), f, reduce="amax", include_self=False)
        return self.fea_compression(pooled)


def _act_bn(x, act: nn.Module, bn: nn.Module):
    return x.replace_feature(bn(act(x.features)))


class ResContextBlock(nn.Module):
    """Two asymmetric branches, (1,3,3)->(3,1,3) and (3,1,3)->(1,3,3), summed. (N, Ci) -> (N, Co)."""

    kernels = ((1, 3, 3), (3, 1, 3))  # branch a: kernels[0] -> kernels[1]; branch b: the reverse

    def __init__(self, bk, cin: int, cout: int, key: str):
        super().__init__()
        k0, k1 = self.kernels
        self.conv1 = bk.SubMConv3d(cin, cout, k0, indice_key=key + "bef1")
        self.bn0 = nn.BatchNorm1d(cout)
        self.conv1_2 = bk.SubMConv3d(cout, cout, k1, indice_key=key + "bef2")
        self.bn0_2 = nn.BatchNorm1d(cout)
        self.conv2 = bk.SubMConv3d(cin, cout, k1, indice_key=key + "bef3")
        self.bn1 = nn.BatchNorm1d(cout)
        self.conv3 = bk.SubMConv3d(cout, cout, k0, indice_key=key + "bef4")
        self.bn2 = nn.BatchNorm1d(cout)
        self.act = nn.LeakyReLU()

    def forward(self, x):
        a = _act_bn(self.conv1_2(_act_bn(self.conv1(x), self.act, self.bn0)), self.act, self.bn0_2)
        b = _act_bn(self.conv3(_act_bn(self.conv2(x), self.act, self.bn1)), self.act, self.bn2)
        return b.replace_feature(b.features + a.features)


class ResBlock(ResContextBlock):
    """The same two branches with the kernels swapped, then a strided 3^3 SparseConv3d (key `key`).
    Returns (pooled, unpooled)."""

    kernels = ((3, 1, 3), (1, 3, 3))

    def __init__(self, bk, cin: int, cout: int, key: str, height_pooling: bool):
        super().__init__(bk, cin, cout, key)
        stride = 2 if height_pooling else (2, 2, 1)
        self.pool = bk.SparseConv3d(cout, cout, 3, stride, 1, indice_key=key)

    def forward(self, x):
        b = super().forward(x)
        return self.pool(b), b


class UpBlock(nn.Module):
    """3^3 conv, inverse conv of `up_key` back to the skip's sites, add the skip, then
    (1,3,3) -> (3,1,3) -> 3^3 convs. (M, Ci) + skip (N, Co) -> (N, Co)."""

    def __init__(self, bk, cin: int, cout: int, key: str, up_key: str):
        super().__init__()
        self.trans_dilao = bk.SubMConv3d(cin, cout, 3, indice_key=key + "new_up")
        self.trans_bn = nn.BatchNorm1d(cout)
        self.conv1 = bk.SubMConv3d(cout, cout, (1, 3, 3), indice_key=key + "up1")
        self.bn1 = nn.BatchNorm1d(cout)
        self.conv2 = bk.SubMConv3d(cout, cout, (3, 1, 3), indice_key=key + "up2")
        self.bn2 = nn.BatchNorm1d(cout)
        self.conv3 = bk.SubMConv3d(cout, cout, 3, indice_key=key + "up3")
        self.bn3 = nn.BatchNorm1d(cout)
        self.up_subm = bk.SparseInverseConv3d(cout, cout, 3, indice_key=up_key)
        self.act = nn.LeakyReLU()

    def forward(self, x, skip):
        u = self.up_subm(_act_bn(self.trans_dilao(x), self.act, self.trans_bn))
        u = u.replace_feature(u.features + skip.features)
        for conv, bn in ((self.conv1, self.bn1), (self.conv2, self.bn2), (self.conv3, self.bn3)):
            u = _act_bn(conv(u), self.act, bn)
        return u


class ReconBlock(nn.Module):
    """Dimension-decomposition gates: x * sum over axes of sigmoid(BN(conv_axis(x))). (N, C) -> (N, C)."""

    def __init__(self, bk, cin: int, cout: int, key: str):
        super().__init__()
        self.conv1 = bk.SubMConv3d(cin, cout, (3, 1, 1), indice_key=key + "bef1")
        self.bn0 = nn.BatchNorm1d(cout)
        self.conv1_2 = bk.SubMConv3d(cin, cout, (1, 3, 1), indice_key=key + "bef2")
        self.bn0_2 = nn.BatchNorm1d(cout)
        self.conv1_3 = bk.SubMConv3d(cin, cout, (1, 1, 3), indice_key=key + "bef3")
        self.bn0_3 = nn.BatchNorm1d(cout)

    def forward(self, x):
        gate = sum(torch.sigmoid(bn(conv(x).features)) for conv, bn in
                   ((self.conv1, self.bn0), (self.conv1_2, self.bn0_2), (self.conv1_3, self.bn0_3)))
        return x.replace_feature(gate * x.features)


class AsymmUNet(nn.Module):
    """Official `Asymm_3d_spconv`: sparse tensor of (V, 16) voxel features -> ((V, num_classes) logits,
    (V, 4C) final voxel features), both on the input sites."""

    def __init__(self, bk, num_classes: int, width: int = 32, in_channels: int = COMPRESSED_DIM):
        super().__init__()
        self._bk = bk
        c = width
        self.downCntx = ResContextBlock(bk, in_channels, c, "pre")
        self.resBlock2 = ResBlock(bk, c, 2 * c, "down2", height_pooling=True)
        self.resBlock3 = ResBlock(bk, 2 * c, 4 * c, "down3", height_pooling=True)
        self.resBlock4 = ResBlock(bk, 4 * c, 8 * c, "down4", height_pooling=False)
        self.resBlock5 = ResBlock(bk, 8 * c, 16 * c, "down5", height_pooling=False)
        self.upBlock0 = UpBlock(bk, 16 * c, 16 * c, "up0", up_key="down5")
        self.upBlock1 = UpBlock(bk, 16 * c, 8 * c, "up1", up_key="down4")
        self.upBlock2 = UpBlock(bk, 8 * c, 4 * c, "up2", up_key="down3")
        self.upBlock3 = UpBlock(bk, 4 * c, 2 * c, "up3", up_key="down2")
        self.ReconNet = ReconBlock(bk, 2 * c, 2 * c, "recon")
        self.logits = bk.SubMConv3d(4 * c, num_classes, 3, indice_key="logit", bias=True)

    def forward(self, x: SparseTensor) -> tuple[SparseTensor, SparseTensor]:
        bk = self._bk
        t = self.downCntx(bk.to_native(x))
        down1c, down1b = self.resBlock2(t)
        down2c, down2b = self.resBlock3(down1c)
        down3c, down3b = self.resBlock4(down2c)
        down4c, down4b = self.resBlock5(down3c)
        up = self.upBlock0(down4c, down4b)
        up = self.upBlock1(up, down3b)
        up = self.upBlock2(up, down2b)
        up1e = self.upBlock3(up, down1b)
        feats = up1e.replace_feature(torch.cat([self.ReconNet(up1e).features, up1e.features], dim=1))
        return bk.from_native(self.logits(feats)), bk.from_native(feats)


class Cylinder3D(nn.Module):
    """Cylinder3D: points -> voxel logits, final voxel features and point logits.

    The module holds the backbone and the vox3D head only (everything kept at inference); the NeRF
    head is a separate module fed with `voxel_features`. `width` is the U-Net's init size C (32 as
    published); `backend` is "auto" | "torch" | "spconv" (segprep.model.sparse.make_backend)."""

    def __init__(self, num_classes: int, width: int = 32, grid: VoxelGrid | None = None, backend: str = "auto"):
        super().__init__()
        self.num_classes, self.width = int(num_classes), int(width)
        self.grid = grid if grid is not None else VoxelGrid.preset("nuscenes")
        bk = make_backend(backend)
        self.backend = bk.name
        self.cylinder_3d_generator = PointEncoder()
        self.cylinder_3d_spconv_seg = AsymmUNet(bk, self.num_classes, self.width)

    @property
    def feature_channels(self) -> int:
        """Channels of `voxel_features` (4C)."""
        return 4 * self.width

    def voxelize(self, points: torch.Tensor | Sequence[torch.Tensor], batch_size: int | None = None):
        """Points -> (point features (N, 9), voxel row of each point (N,), voxel indices (V, 4) int32
        sorted by linear key with their keys (V,), batch size)."""
        xyzi, batch, n = _flatten(points)
        if batch_size is None:
            batch_size = n if n is not None else int(batch.max()) + 1 if batch.numel() else 1
        feats, vox = point_features(xyzi, self.grid)
        key = linear_key(torch.cat([batch[:, None], vox], dim=1), self.grid.size)
        ukey, row = torch.unique(key, sorted=True, return_inverse=True)
        return feats, row, decode_key(ukey, self.grid.size), ukey, int(batch_size)

    def forward(self, points: torch.Tensor | Sequence[torch.Tensor], batch_size: int | None = None) -> dict:
        """points: a list of (N_b, >= 4) scans (x, y, z, intensity) or one (N, 5) tensor (batch, x, y, z,
        intensity). Returns
          voxel_logits: SparseTensor (V, num_classes) at the occupied voxels,
          voxel_features: SparseTensor (V, 4C) on the same sites (what the NeRF head interpolates),
          point_logits: (N, num_classes), each point's voxel logits (points in input order),
          point_voxel_row: (N,) int64 row of each point's voxel in both sparse tensors."""
        feats, row, indices, keys, batch_size = self.voxelize(points, batch_size)
        pooled = self.cylinder_3d_generator(feats, row, indices.shape[0])
        x = SparseTensor(pooled, indices, self.grid.size, batch_size)
        x._keys = keys
        logits, vfeats = self.cylinder_3d_spconv_seg(x)
        if logits.indices.shape[0] != indices.shape[0]:
            raise RuntimeError("the sparse backend changed the voxel set")
        return {"voxel_logits": logits, "voxel_features": vfeats, "point_logits": logits.features[row],
                "point_voxel_row": row}

    @classmethod
    def from_state_dict(cls, state_dict: dict, prefix: str = "", grid: VoxelGrid | None = None,
                        backend: str = "auto") -> Cylinder3D:
        """Inference model (backbone + vox3D head) from a state dict that may hold more (e.g. a training
        checkpoint with a NeRF head): only keys under `prefix` are read; num_classes and width come
        from the weights. Weights that do not fit (another architecture, an edited file) raise WeightsMismatch."""
        own = {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}
        sizes = []
        for key, what in (("cylinder_3d_spconv_seg.logits.weight", "number of classes"),
                          ("cylinder_3d_spconv_seg.downCntx.conv1.weight", "width")):
            v = own.get(key)
            if not isinstance(v, torch.Tensor) or v.dim() < 1:
                raise WeightsMismatch(f"the weights are not Cylinder3D's: no tensor {prefix}{key}, which gives its "
                                      f"{what} ({len(own)} keys under {prefix!r})")
            sizes.append(int(v.shape[0]))
        model = cls(sizes[0], width=sizes[1], grid=grid, backend=backend)
        load_weights(model, own, prefix)
        return model


class WeightsMismatch(ValueError):
    """A state dict that does not fit the module it is loaded into; the message says what, in one line."""


def load_weights(module: nn.Module, state_dict: dict, prefix: str = "") -> None:
    """module.load_state_dict(state_dict, strict=True), but weights that do not fit raise WeightsMismatch telling
    the first missing and unexpected key with their counts, or the first tensor of another shape (torch's
    RuntimeError runs on for a line per key). Keys are told with `prefix`, as the file holds them."""
    own = module.state_dict()
    missing = [k for k in own if k not in state_dict]
    unexpected = [k for k in state_dict if k not in own]
    name = type(module).__name__
    if missing or unexpected:
        extra = "unexpected key" + "s" * (len(unexpected) > 1)
        told = [f"{len(keys)} {what} (first: {prefix}{keys[0]})"
                for keys, what in ((missing, f"of its {len(own)} keys missing"), (unexpected, extra)) if keys]
        raise WeightsMismatch(f"the weights do not fit the {name}: " + ", ".join(told))
    wrong = [k for k, v in own.items()
             if not isinstance(state_dict[k], torch.Tensor) or state_dict[k].shape != v.shape]
    if wrong:
        k, w = wrong[0], state_dict[wrong[0]]
        has = f"has shape {tuple(w.shape)}" if isinstance(w, torch.Tensor) else f"is not a tensor ({type(w).__name__})"
        raise WeightsMismatch(f"the weights do not fit the {name}: {prefix}{k} {has} where the model has "
                              f"{tuple(own[k].shape)} ({len(wrong)} of its {len(own)} tensors differ)")
    module.load_state_dict(state_dict, strict=True)


def _flatten(points) -> tuple[torch.Tensor, torch.Tensor, int | None]:
    """List of (N_b, >= 4) or (N, 5) batched -> ((N, 4) x, y, z, intensity, (N,) int64 batch, number
    of scans if known from a list)."""
    if isinstance(points, torch.Tensor):
        if points.dim() != 2 or points.shape[1] != 5:
            raise ValueError(f"batched points must be (N, 5) batch, x, y, z, intensity; got {tuple(points.shape)}")
        return points[:, 1:5], points[:, 0].long(), None
    scans = list(points)
    for s in scans:
        if s.dim() != 2 or s.shape[1] < 4:
            raise ValueError(f"each scan must be (N, >= 4) x, y, z, intensity; got {tuple(s.shape)}")
    xyzi = torch.cat([s[:, :4] for s in scans])
    batch = torch.cat([torch.full((len(s),), b, dtype=torch.int64, device=s.device) for b, s in enumerate(scans)])
    return xyzi, batch, len(scans)
