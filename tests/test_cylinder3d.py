"""Cylinder3D: shapes, point/voxel consistency, gradients, determinism, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from segprep.model import Cylinder3D, SparseTensor, point_features
from segprep.synth import nuscenes as synth_nusc
from segprep.synth.world import World
from segprep.voxel_grid import VoxelGrid

pytestmark = pytest.mark.usefixtures("one_torch_thread")

NUM_CLASSES = 16



@pytest.fixture(scope="module")
def scans():
    """Two synthetic 32-beam scans (different poses), subsampled to ~4k points each: (N, 4) float32."""
    world = World(seed=0, duration_s=1)
    out = []
    for b, t in enumerate((0.0, 0.5)):
        T = world.ego_pose(t) @ synth_nusc.sensor_T(synth_nusc.LIDAR)
        s = world.lidar_scan(T, synth_nusc.LIDAR_ELEVATIONS_DEG, synth_nusc.LIDAR_N_AZIMUTH, 60.0)
        pts = np.column_stack([s["points"], s["intensity"] * 255]).astype(np.float32)
        out.append(torch.from_numpy(pts[b::8].copy()))
    return out


def build(width=8, seed=0, **kw):
    torch.manual_seed(seed)
    return Cylinder3D(NUM_CLASSES, width=width, backend="torch", **kw)


def test_point_features_match_the_grid():
    grid = VoxelGrid.preset("nuscenes")
    pts = torch.tensor([[3.0, 4.0, -1.0, 7.0], [-10.0, 0.5, 1.5, 0.0], [60.0, -1.0, 5.0, 1.0]])
    feats, vox = point_features(pts, grid)
    assert feats.shape == (3, 9) and feats.dtype == torch.float32 and vox.dtype == torch.int64
    assert torch.equal(vox, torch.from_numpy(grid.point_voxels(pts[:, :3].numpy())))
    rho, phi = np.hypot(3.0, 4.0), np.arctan2(4.0, 3.0)
    centre = grid.voxel_centre(vox[0].numpy())
    expected = [rho - centre[0], phi - centre[1], -1.0 - centre[2], rho, phi, -1.0, 3.0, 4.0, 7.0]
    np.testing.assert_allclose(feats[0].numpy(), expected, atol=1e-6)
    assert vox[2].tolist() == [239, vox[2, 1].item(), 19]  # clipped into the last rho and z bins


def test_forward_shapes_and_point_logits(scans):
    model = build()
    out = model(scans)
    logits, feats, rows = out["voxel_logits"], out["voxel_features"], out["point_voxel_row"]
    n = sum(len(s) for s in scans)
    assert isinstance(logits, SparseTensor) and isinstance(feats, SparseTensor)
    assert logits.features.shape[1] == NUM_CLASSES and feats.features.shape[1] == 4 * 8 == model.feature_channels
    assert torch.equal(logits.indices, feats.indices) and logits.spatial_shape == (240, 180, 20)
    assert logits.batch_size == 2
    logits.check()
    assert out["point_logits"].shape == (n, NUM_CLASSES) and rows.shape == (n,) and rows.dtype == torch.int64
    # each point reads exactly the logits of its own voxel
    assert torch.equal(out["point_logits"], logits.features[rows])
    grid = model.grid
    expect = torch.cat([torch.cat([torch.full((len(s), 1), b), torch.from_numpy(grid.point_voxels(s[:, :3].numpy()))], 1)
                        for b, s in enumerate(scans)])
    assert torch.equal(logits.indices[rows].long(), expect)
    assert torch.unique(rows).numel() == logits.indices.shape[0]  # every voxel holds a point


def test_batched_input_equals_list(scans):
    model = build().eval()
    batched = torch.cat([torch.cat([torch.full((len(s), 1), float(b)), s], 1) for b, s in enumerate(scans)])
    with torch.no_grad():
        a, b = model(scans), model(batched)
    assert torch.equal(a["point_logits"], b["point_logits"])
    assert torch.equal(a["voxel_features"].features, b["voxel_features"].features)


def test_backward_reaches_every_parameter(scans):
    model = build()
    out = model(scans)
    labels = torch.randint(0, NUM_CLASSES, (out["point_logits"].shape[0],), generator=torch.Generator().manual_seed(0))
    loss = nn.functional.cross_entropy(out["point_logits"], labels)
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name


def test_deterministic_with_seed(scans):
    a, b = build(seed=3), build(seed=3)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    oa, ob = a(scans), b(scans)
    assert torch.equal(oa["point_logits"], ob["point_logits"])
    assert not torch.equal(build(seed=4)(scans)["point_logits"], oa["point_logits"])


def test_one_and_two_threads(scans):
    """Inference is bitwise identical; in training mode BatchNorm's batch statistics are reduced in a
    thread-dependent order; ~40 BN layers amplify that rounding to ~1e-4 of the logits' scale."""
    scans = [s[:600] for s in scans]  # two threads on a loaded 2-core CI machine are slow
    model = build()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    res = {}
    for n in (2, 1):  # ends on conftest.py's one thread
        torch.set_num_threads(n)
        model.load_state_dict(state)  # the training pass below moves BN's running statistics
        model.eval()
        with torch.no_grad():
            inf = model(scans)["point_logits"]
        model.train()
        model.zero_grad()
        out = model(scans)
        out["point_logits"].square().mean().backward()
        res[n] = (inf, out["point_logits"].detach(), model.cylinder_3d_spconv_seg.logits.weight.grad.clone())
    assert torch.equal(res[1][0], res[2][0])
    scale = res[1][1].abs().max()
    torch.testing.assert_close(res[1][1], res[2][1], rtol=0, atol=1e-3 * scale)
    torch.testing.assert_close(res[1][2], res[2][2], rtol=0, atol=1e-3 * res[1][2].abs().max())


def test_parameter_count():
    """Published width 32: 55,726,736 parameters in the U-Net + head (the official Asymm_3d_spconv with
    16 classes has exactly as many) and 112,802 in the point branch."""
    model = Cylinder3D(NUM_CLASSES, width=32, backend="torch")
    seg = sum(p.numel() for p in model.cylinder_3d_spconv_seg.parameters())
    pts = sum(p.numel() for p in model.cylinder_3d_generator.parameters())
    assert (seg, pts) == (55_726_736, 112_802)
    assert model.feature_channels == 128


def test_inference_model_from_training_checkpoint(scans):
    class Trainer(nn.Module):  # what a training wrapper looks like: backbone + a separate NeRF head
        def __init__(self):
            super().__init__()
            self.net = build(width=8, seed=1)
            self.nerf = nn.Sequential(nn.Linear(32, 64), nn.ReLU(), nn.Linear(64, NUM_CLASSES + 1))

    trainer = Trainer()
    sd = trainer.state_dict()
    model = Cylinder3D.from_state_dict(sd, prefix="net.", backend="torch").eval()
    assert model.width == 8 and model.num_classes == NUM_CLASSES
    assert not any("nerf" in k for k in model.state_dict())
    assert model.state_dict().keys() == trainer.net.state_dict().keys()
    trainer.eval()
    with torch.no_grad():
        assert torch.equal(model(scans)["point_logits"], trainer.net(scans)["point_logits"])


def test_spconv_backend_loads_torch_weights(scans):
    """Same state dict, same forward (spconv's CPU build: one thread, forward only: wrong with several)."""
    pytest.importorskip("spconv.pytorch")
    mine = build().eval()
    g = torch.Generator().manual_seed(0)
    for m in mine.modules():  # non-trivial BN so that every layer matters
        if isinstance(m, nn.BatchNorm1d):
            m.running_mean.normal_(0, 0.1, generator=g)
            m.running_var.uniform_(0.5, 1.5, generator=g)
    twin = Cylinder3D(NUM_CLASSES, width=8, backend="spconv").eval()
    assert {k: v.shape for k, v in twin.state_dict().items()} == {k: v.shape for k, v in mine.state_dict().items()}
    twin.load_state_dict(mine.state_dict())
    twin.cylinder_3d_spconv_seg.logits.train()  # spconv's CPU path adds the bias only in training mode
    with torch.no_grad():  # one thread (autouse fixture)
        a, b = mine(scans), twin(scans)
    assert torch.equal(a["voxel_logits"].indices, b["voxel_logits"].indices)
    torch.testing.assert_close(b["voxel_features"].features, a["voxel_features"].features, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(b["point_logits"], a["point_logits"], atol=1e-5, rtol=1e-5)
