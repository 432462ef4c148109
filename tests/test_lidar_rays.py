"""Config `lidar_rays` (not in the paper): rays from the LiDAR through labeled points, supervised with their labels."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from segprep.errors import InputError
from test_train import shared_data, tiny

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return shared_data(tmp_path_factory)


def test_lidar_rays_aim_from_the_origin_at_the_chosen_points():
    from segprep.train.data import Item, collate
    from segprep.train.objective import lidar_rays

    pts = np.array([[10, 0, 0, 1], [0, 20, 0, 1], [1, 0, 0, 1], [0, 0, 60, 1]], np.float32)  # 1 m, 60 m: out of range
    a = Item(0, 0, pts, np.array([3, 4, 5, 6]), lidar_point=np.array([0, 1, 2, 3]), lidar_origin=np.zeros(3))
    b = Item(0, 1, pts + np.float32([5, 5, 0, 0]), np.array([7, 8, 9, 10]), lidar_point=np.array([1]),
             lidar_origin=np.array([5.0, 5.0, 0.0]))
    batch = collate([a, b])
    o, d, rb, lab = lidar_rays(batch, torch.linspace(2.3, 50.0, 458, dtype=torch.float64))
    assert rb.tolist() == [0, 0, 1] and lab.tolist() == [3, 4, 8]
    assert torch.allclose(o, torch.tensor([[0.0, 0, 0], [0, 0, 0], [5, 5, 0]], dtype=torch.float64))
    assert torch.allclose(d, torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 1, 0]], dtype=torch.float64))


def test_lidar_rays_need_a_nerf_head(data):
    with pytest.raises(InputError, match="lidar_rays needs a NeRF head"):
        tiny(data, mode="sup-only", lidar_rays=8)


def test_lidar_ray_term_is_trained_and_logged(data, tmp_path):
    from segprep.train.engine import train

    train(tiny(data, lidar_rays=64, max_steps=2), tmp_path / "run")
    rows = [json.loads(line) for line in open(tmp_path / "run" / "metrics.jsonl")]
    assert len(rows) == 2 and all(r["lidar2d"] > 0 and 0 <= r["lidar_opacity"] <= 1 for r in rows)
    for r in rows:  # added to the paper's terms with its weight (1.0)
        paper = 0.5 * r["vox3d"] + r["gamma"] * r["nerf3d"] + 0.1 * r["nerf2d"]
        assert r["loss"] == pytest.approx(paper + 1.0 * r["lidar2d"], rel=1e-4)
