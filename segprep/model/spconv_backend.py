"""spconv 2.x adapter: the layers of `segprep.model.sparse` with the same constructor arguments,
backed by `spconv.pytorch` (its CUDA kernels; install `spconv-cu12x` on a GPU machine).

Weights are spconv 2.2+'s (out, k0, k1, k2, in) in both backends and the parameter names are the same
(`weight`, `bias`), so state dicts load across backends unchanged. Importing this module imports spconv.

spconv's CPU build computes wrong results with more than one thread (spconv 2.3.8: a max error of 0.4-0.5
against dense conv3d, varying run to run) and its backward pass asserts CUDA, so `to_native` refuses CPU
features unless torch runs single-threaded, and training on the CPU must use the torch backend.
"""

from __future__ import annotations

from types import SimpleNamespace

import spconv.pytorch as spconv
import torch

from segprep.model.sparse import SparseTensor, linear_key

__all__ = ["SparseConv3d", "SparseInverseConv3d", "SubMConv3d", "backend", "from_native", "to_native"]


class SubMConv3d(spconv.SubMConv3d):
    def __init__(self, in_channels, out_channels, kernel_size, *, stride=1, padding=0, dilation=1,
                 indice_key=None, bias=False):
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=padding,
                         dilation=dilation, bias=bias, indice_key=indice_key)


class SparseConv3d(spconv.SparseConv3d):
    def __init__(self, in_channels, out_channels, kernel_size, stride=1, padding=0, *, dilation=1,
                 indice_key=None, bias=False):
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=padding,
                         dilation=dilation, bias=bias, indice_key=indice_key)


class SparseInverseConv3d(spconv.SparseInverseConv3d):
    def __init__(self, in_channels, out_channels, kernel_size, indice_key, *, bias=False):
        super().__init__(in_channels, out_channels, kernel_size, indice_key=indice_key, bias=bias)


def to_native(st: SparseTensor) -> spconv.SparseConvTensor:
    """SparseTensor -> spconv.SparseConvTensor (same feature and index tensors)."""
    if not st.features.is_cuda and torch.get_num_threads() != 1:
        raise RuntimeError("spconv on the CPU is only correct with one thread: call torch.set_num_threads(1) "
                           "or use the torch backend")
    return spconv.SparseConvTensor(st.features, st.indices, list(st.spatial_shape), st.batch_size)


def from_native(t: spconv.SparseConvTensor) -> SparseTensor:
    """spconv.SparseConvTensor -> SparseTensor (rows sorted by linear key if spconv left them unsorted)."""
    shape = tuple(int(s) for s in t.spatial_shape)
    key = linear_key(t.indices, shape)
    if key.numel() > 1 and not bool((key[1:] > key[:-1]).all()):
        return SparseTensor.from_coords(t.features, t.indices, shape, t.batch_size)
    out = SparseTensor(t.features, t.indices, shape, t.batch_size)
    out._keys = key
    return out


def backend() -> SimpleNamespace:
    return SimpleNamespace(name="spconv", SubMConv3d=SubMConv3d, SparseConv3d=SparseConv3d,
                           SparseInverseConv3d=SparseInverseConv3d, to_native=to_native,
                           from_native=from_native)
