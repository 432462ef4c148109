"""Cylinder3D and its sparse convolutions (pure PyTorch, or spconv on CUDA)."""

from segprep.model.cylinder3d import Cylinder3D, point_features
from segprep.model.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseTensor,
    SubMConv3d,
    make_backend,
)

__all__ = [
    "Cylinder3D",
    "SparseConv3d",
    "SparseInverseConv3d",
    "SparseTensor",
    "SubMConv3d",
    "make_backend",
    "point_features",
]
