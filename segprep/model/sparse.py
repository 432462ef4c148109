"""Sparse voxel tensors and sparse 3D convolutions: the container, the backend interface and the
pure-PyTorch backend.

Conventions (those of spconv 2.x, so that layers, weights and results carry over between backends):

- `SparseTensor.indices` (N, 4) int32 rows (batch, i, j, k), unique, sorted by the linear key
  ((b * D0 + i) * D1 + j) * D2 + k; `features` (N, C).
- Weights are (out, k0, k1, k2, in) (spconv's KRSC layout, the only one since spconv 2.2), so a state
  dict loads into either backend unchanged. Kernel offset index = C-order flat index of (k0, k1, k2).
- All convolutions are cross-correlations like `torch.nn.functional.conv3d`:
  * submanifold (`SubMConv3d`): output sites = input sites; out[y] = sum_d in[y + d] W[d + c] over the
    offsets d in [-c, c], c = kernel_size // 2 (odd kernels; `padding` is ignored, as in spconv);
  * strided (`SparseConv3d`): out[y] = sum_k in[y * s - p + k] W[k]; the output sites are every y in
    the output shape floor((D + 2p - K) / s) + 1 that has at least one input site x = y * s - p + k
    (exact division, spconv's rule), so the active set dilates by the kernel;
  * inverse (`SparseInverseConv3d`): the transpose of the strided conv with the same `indice_key`,
    out[x] = sum_k in[y] W[k] over its pairs (x = y * s - p + k); it restores exactly that conv's input
    sites (= `conv_transpose3d` evaluated there).
- No periodic padding in phi (j): Cylinder3D's own spconv convolutions do not wrap the angular axis,
  and neither does this backend.

Pair maps ("kernel maps") are built once per index set and kernel: SubMConv3d layers with the same
`indice_key`, or simply the same kernel on the same index set, reuse them within a forward pass, and a
SparseInverseConv3d uses the stored map of the SparseConv3d with its key (spconv's `indice_dict`).

Execution: per kernel offset, gather the input rows of that offset's pairs, multiply by W[offset] and
`index_add_` into the output rows; voxels are vectorised, only the kernel offsets are looped over.
Within one offset every output row (and, in the backward pass, every input row) occurs at most once, so
no scatter has colliding indices and the results do not depend on scheduling: forward and input
gradients are bitwise identical for any `torch.set_num_threads` (and deterministic on CUDA). The weight
gradient sums over all pairs of an offset; BLAS splits such long reductions between threads, so it is
summed in fixed 256-pair blocks (a batched GEMM) and then a fixed pairwise tree, which makes it
thread-count independent too. The backward pass is written out (a custom autograd Function) so that it
keeps only the input features, not one gathered copy per kernel offset.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace

import torch
from torch import nn

__all__ = [
    "KernelMap",
    "SparseConv3d",
    "SparseInverseConv3d",
    "SparseTensor",
    "SubMConv3d",
    "conv_output_shape",
    "decode_key",
    "linear_key",
    "make_backend",
    "sparse_conv",
    "spconv_cuda_available",
    "strided_map",
    "subm_map",
]

_IntOr3 = int | Sequence[int]


def _triple(v: _IntOr3) -> tuple[int, int, int]:
    t = (int(v),) * 3 if isinstance(v, int) else tuple(int(x) for x in v)
    if len(t) != 3:
        raise ValueError(f"expected an int or 3 ints, got {v!r}")
    return t


def linear_key(indices: torch.Tensor, spatial_shape: Sequence[int]) -> torch.Tensor:
    """(N, 4) (batch, i, j, k) -> (N,) int64 key ((b * D0 + i) * D1 + j) * D2 + k."""
    d0, d1, d2 = (int(s) for s in spatial_shape)
    ind = indices.to(torch.int64)
    return ((ind[:, 0] * d0 + ind[:, 1]) * d1 + ind[:, 2]) * d2 + ind[:, 3]


def decode_key(key: torch.Tensor, spatial_shape: Sequence[int]) -> torch.Tensor:
    """Inverse of `linear_key`: (N,) int64 -> (N, 4) int32."""
    d0, d1, d2 = (int(s) for s in spatial_shape)
    k = key % d2
    rest = key // d2
    j = rest % d1
    rest = rest // d1
    return torch.stack([rest // d0, rest % d0, j, k], dim=1).to(torch.int32)


@dataclass(eq=False)
class SparseTensor:
    """A batch of sparse voxel grids.

    features: (N, C) float. indices: (N, 4) int32 (batch, i, j, k) with i = rho, j = phi, k = z index;
    unique rows sorted by `linear_key`. spatial_shape: (D0, D1, D2), e.g. (240, 180, 20).
    `indice_dict` (not a constructor argument) carries the kernel maps of the convolutions this tensor
    descends from, keyed by `indice_key`, as spconv's tensors do."""

    features: torch.Tensor
    indices: torch.Tensor
    spatial_shape: tuple[int, int, int]
    batch_size: int
    indice_dict: dict = field(default_factory=dict, init=False, repr=False)
    _keys: torch.Tensor | None = field(default=None, init=False, repr=False)
    _maps: dict = field(default_factory=dict, init=False, repr=False)  # shared by tensors on one index set

    def __post_init__(self):
        self.spatial_shape = tuple(int(s) for s in self.spatial_shape)
        self.batch_size = int(self.batch_size)
        if self.indices.dim() != 2 or self.indices.shape[1] != 4:
            raise ValueError(f"indices must be (N, 4), got {tuple(self.indices.shape)}")
        if self.features.dim() != 2 or self.features.shape[0] != self.indices.shape[0]:
            raise ValueError(f"features {tuple(self.features.shape)} do not match indices "
                             f"{tuple(self.indices.shape)}")
        if self.indices.dtype != torch.int32:
            self.indices = self.indices.to(torch.int32)

    @classmethod
    def from_coords(cls, features: torch.Tensor, indices: torch.Tensor, spatial_shape: Sequence[int],
                    batch_size: int) -> SparseTensor:
        """Build from unsorted rows (sorted here; duplicate rows are an error)."""
        key = linear_key(indices, spatial_shape)
        key, order = torch.sort(key)
        if key.numel() > 1 and bool((key[1:] == key[:-1]).any()):
            raise ValueError("duplicate voxel indices")
        out = cls(features[order], indices[order].to(torch.int32), tuple(spatial_shape), batch_size)
        out._keys = key
        return out

    @property
    def keys(self) -> torch.Tensor:
        """(N,) int64 sorted linear keys (cached)."""
        if self._keys is None:
            self._keys = linear_key(self.indices, self.spatial_shape)
        return self._keys

    def lookup(self, indices: torch.Tensor) -> torch.Tensor:
        """(M, 4) (batch, i, j, k) -> (M,) int64 row of each voxel, -1 where absent or out of bounds."""
        return _lookup(self.keys, indices.to(torch.int64), self.spatial_shape, self.batch_size)

    def replace_features(self, features: torch.Tensor) -> SparseTensor:
        """Same sites (and kernel-map caches), new (N, C') features."""
        out = SparseTensor(features, self.indices, self.spatial_shape, self.batch_size)
        out.indice_dict, out._keys, out._maps = self.indice_dict, self._keys, self._maps
        return out

    replace_feature = replace_features  # spconv's spelling, so blocks run on either backend's tensors

    def dense(self) -> torch.Tensor:
        """(B, C, D0, D1, D2) dense tensor, zeros at inactive sites (for tests)."""
        b, c = self.batch_size, self.features.shape[1]
        out = self.features.new_zeros(b, *self.spatial_shape, c)
        ind = self.indices.long()
        out[ind[:, 0], ind[:, 1], ind[:, 2], ind[:, 3]] = self.features
        return out.permute(0, 4, 1, 2, 3).contiguous()

    def check(self) -> None:
        """Raise ValueError unless indices are in bounds, unique and sorted by linear key."""
        ind = self.indices.long()
        hi = torch.tensor([self.batch_size, *self.spatial_shape], device=ind.device)
        if ind.numel() and bool(((ind < 0) | (ind >= hi)).any()):
            raise ValueError("indices out of bounds")
        key = linear_key(ind, self.spatial_shape)
        if key.numel() > 1 and not bool((key[1:] > key[:-1]).all()):
            raise ValueError("indices are not unique and sorted by linear key")


def _lookup(keys: torch.Tensor, q: torch.Tensor, shape: Sequence[int], batch_size: int) -> torch.Tensor:
    """Rows of query coordinates q (..., 4) int64 in the sorted key array, -1 where absent."""
    hi = torch.tensor([batch_size, *shape], device=q.device)
    inside = ((q >= 0) & (q < hi)).all(-1)
    qk = linear_key(q.reshape(-1, 4), shape).reshape(q.shape[:-1])
    if keys.numel() == 0:
        return torch.full_like(qk, -1)
    pos = torch.searchsorted(keys, qk).clamp_(max=keys.numel() - 1)
    return torch.where(inside & (keys[pos] == qk), pos, -1)


# ---- kernel maps ---------------------------------------------------------------------------------

@dataclass
class KernelMap:
    """The (input row, output row) pairs of one convolution, grouped by kernel offset.

    pairs: list of (offset index k, in_rows (P,), out_rows (P,)) for the offsets that have pairs; within
    one offset both row lists are duplicate-free. identity: offset index whose pairs are (r, r) for all
    rows (the submanifold centre), handled without gather/scatter; -1 if none."""

    pairs: list[tuple[int, torch.Tensor, torch.Tensor]]
    num_in: int
    num_out: int
    ksize: tuple[int, int, int]
    subm: bool
    in_indices: torch.Tensor
    out_indices: torch.Tensor
    in_shape: tuple[int, int, int]
    out_shape: tuple[int, int, int]
    identity: int = -1
    stride: tuple[int, int, int] = (1, 1, 1)
    padding: tuple[int, int, int] = (0, 0, 0)
    in_keys: torch.Tensor | None = None  # sorted keys of in_indices, for the inverse conv's output
    in_maps: dict | None = None  # subm map cache of the input index set, shared with the inverse output

    def transposed(self) -> KernelMap:
        """The map of the transposed convolution (inputs and outputs swapped)."""
        return KernelMap([(k, o, i) for k, i, o in self.pairs], self.num_out, self.num_in, self.ksize,
                         self.subm, self.out_indices, self.in_indices, self.out_shape, self.in_shape,
                         self.identity, self.stride, self.padding)


def _offsets(ksize: tuple[int, int, int], device) -> torch.Tensor:
    """(K, 3) int64 kernel positions (k0, k1, k2) in C order, i.e. weight offset order."""
    return torch.tensor(list(itertools.product(*(range(k) for k in ksize))), dtype=torch.int64,
                        device=device).reshape(-1, 3)


def _group(valid_t: torch.Tensor):
    """valid_t (K, N) bool -> (offset ids, row ids, counts per offset), sorted by offset then row."""
    kk, rr = valid_t.nonzero(as_tuple=True)
    counts = torch.bincount(kk, minlength=valid_t.shape[0]).tolist()
    return kk, rr, counts


def subm_map(x: SparseTensor, ksize: tuple[int, int, int]) -> KernelMap:
    """Pairs of a submanifold conv on x's sites: site r sees site r' = lookup(r + offset - centre)."""
    if any(k % 2 == 0 for k in ksize):
        raise ValueError(f"submanifold convolution needs odd kernel sizes, got {ksize}")
    ind = x.indices.to(torch.int64)
    n = ind.shape[0]
    centre = torch.tensor([k // 2 for k in ksize], device=ind.device)
    delta = _offsets(ksize, ind.device) - centre  # (K, 3)
    q = ind[None].repeat(delta.shape[0], 1, 1)  # (K, N, 4)
    q[..., 1:] += delta[:, None, :]
    rows = _lookup(x.keys, q, x.spatial_shape, x.batch_size)  # (K, N)
    kc = int(delta.shape[0]) // 2  # centre offset: the identity pairs
    rows[kc] = -1
    kk, rr, counts = _group(rows >= 0)
    in_rows = rows[kk, rr]
    pairs = [(k, i, o) for k, (i, o, c) in enumerate(zip(in_rows.split(counts), rr.split(counts), counts)) if c]
    return KernelMap(pairs, n, n, ksize, True, x.indices, x.indices, x.spatial_shape, x.spatial_shape,
                     identity=kc if n else -1)


def conv_output_shape(shape, ksize, stride, padding) -> tuple[int, int, int]:
    """spconv's get_conv_output_size (dilation 1): (D + 2p - K) // s + 1 per axis."""
    out = tuple((d + 2 * p - k) // s + 1 for d, k, s, p in zip(shape, ksize, stride, padding))
    if any(o <= 0 for o in out):
        raise ValueError(f"output spatial shape {out} from input {tuple(shape)}, kernel {ksize}, "
                         f"stride {stride}, padding {padding}")
    return out


def strided_map(x: SparseTensor, ksize, stride, padding) -> tuple[KernelMap, torch.Tensor]:
    """The map and the sorted keys of its output sites."""
    out_shape = conv_output_shape(x.spatial_shape, ksize, stride, padding)
    ind = x.indices.to(torch.int64)
    dev = ind.device
    s = torch.tensor(stride, device=dev)
    num = ind[None, :, 1:] + torch.tensor(padding, device=dev) - _offsets(ksize, dev)[:, None, :]  # (K, N, 3)
    y = torch.div(num, s, rounding_mode="floor")
    valid = ((num - y * s) == 0).all(-1) & (y >= 0).all(-1) & (y < torch.tensor(out_shape, device=dev)).all(-1)
    kk, rr, counts = _group(valid)
    cand = torch.cat([ind[rr, :1], y[kk, rr]], dim=1)
    uniq, out_rows = torch.unique(linear_key(cand, out_shape), sorted=True, return_inverse=True)
    out_indices = decode_key(uniq, out_shape)
    pairs = [(k, i, o) for k, (i, o, c) in enumerate(zip(rr.split(counts), out_rows.split(counts), counts)) if c]
    return KernelMap(pairs, ind.shape[0], uniq.numel(), tuple(ksize), False, x.indices, out_indices,
                     x.spatial_shape, out_shape, stride=tuple(stride), padding=tuple(padding)), uniq


# ---- the convolution itself ------------------------------------------------------------------------

def _weight_grad(g: torch.Tensor, x: torch.Tensor, block: int = 256) -> torch.Tensor:
    """g^T x for (P, Co), (P, Ci) -> (Co, Ci), summed over fixed blocks of 256 rows (one batched GEMM)
    in a fixed order: a plain mm lets BLAS split this long reduction between threads, which would make
    the weight gradient depend on the thread count."""
    full = g.shape[0] // block * block
    if not full:
        return g.T @ x
    part = torch.bmm(g[:full].view(-1, block, g.shape[1]).transpose(1, 2), x[:full].view(-1, block, x.shape[1]))
    if full < g.shape[0]:
        part[0] += g[full:].T @ x[full:]
    n = part.shape[0]
    while n > 1:  # in-place pairwise tree: block i += block n - h + i
        h = n // 2
        part[:h] += part[n - h:n]
        n -= h
    return part[0]


class _SparseConvFunction(torch.autograd.Function):
    """out (num_out, Co) = sum over pairs (k, i, o) of x[i] @ w[:, k].T, with w (Co, K, Ci)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, kmap: KernelMap):
        ctx.kmap = kmap
        ctx.save_for_backward(x, w)
        return _apply_pairs(x, w.transpose(0, 2), kmap, kmap.num_out, transpose=False)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: torch.Tensor):
        x, w = ctx.saved_tensors
        kmap = ctx.kmap
        g = g.contiguous()
        gx = gw = None
        if ctx.needs_input_grad[0]:
            gx = _apply_pairs(g, w, kmap, kmap.num_in, transpose=True)
        if ctx.needs_input_grad[1]:
            gw = torch.zeros_like(w)
            if kmap.identity >= 0:
                gw[:, kmap.identity] = _weight_grad(g, x)
            for k, i, o in kmap.pairs:
                gw[:, k] = _weight_grad(g.index_select(0, o), x.index_select(0, i))
        return gx, gw, None


def _apply_pairs(x, wk, kmap: KernelMap, n_rows: int, transpose: bool) -> torch.Tensor:
    """sum over offsets of x[src] @ wk[:, k] scattered to dst: the forward (x = input features, wk =
    (Ci, K, Co) view) or, with transpose, the input gradient (x = output grads, wk = (Co, K, Ci))."""
    if kmap.identity >= 0:
        out = x @ wk[:, kmap.identity]
    else:
        out = x.new_zeros(n_rows, wk.shape[2])
    for k, i, o in kmap.pairs:
        src, dst = (o, i) if transpose else (i, o)
        out.index_add_(0, dst, x.index_select(0, src) @ wk[:, k])
    return out


def sparse_conv(x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """Apply the pairs of `kmap` with a (Co, k0, k1, k2, Ci) weight to (num_in, Ci) features.

    The weight is used in place as (Co, K, Ci) (the GEMMs read its slices transposed, no copies).
    Under autocast, features and weight are cast to the autocast dtype (as spconv does under AMP)."""
    w = weight.reshape(weight.shape[0], -1, weight.shape[-1])
    dev = x.device.type
    if torch.is_autocast_enabled(dev):
        dt = torch.get_autocast_dtype(dev)
        x, w = x.to(dt), w.to(dt)
    elif x.dtype != w.dtype:
        w = w.to(x.dtype)
    with torch.autocast(dev, enabled=False):
        return _SparseConvFunction.apply(x.contiguous(), w.contiguous(), kmap)


class _SparseConvModule(nn.Module):
    """Shared parameters and initialisation (spconv's: Kaiming uniform, a = sqrt(5), fan_in = Ci * K)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: _IntOr3, bias: bool,
                 indice_key: str | None):
        super().__init__()
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.kernel_size = _triple(kernel_size)
        self.indice_key = indice_key
        self.weight = nn.Parameter(torch.empty(out_channels, *self.kernel_size, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        fan_in = self.in_channels * math.prod(self.kernel_size)
        bound = nn.init.calculate_gain("leaky_relu", math.sqrt(5)) * math.sqrt(3.0 / fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -1 / math.sqrt(fan_in), 1 / math.sqrt(fan_in))

    def _run(self, x: SparseTensor, kmap: KernelMap) -> torch.Tensor:
        if x.features.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__}: expected {self.in_channels} channels, got "
                             f"{x.features.shape[1]}")
        out = sparse_conv(x.features, self.weight, kmap)
        return out + self.bias.to(out.dtype) if self.bias is not None else out

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"indice_key={self.indice_key!r}, bias={self.bias is not None}")


class SubMConv3d(_SparseConvModule):
    """Submanifold sparse conv: output sites = input sites, kernel centred on each site.

    (N, Ci) -> (N, Co). `stride`, `padding` and `dilation` exist for spconv's signature: stride and
    dilation must be 1, padding is ignored (spconv centres submanifold kernels regardless)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: _IntOr3, *, stride: _IntOr3 = 1,
                 padding: _IntOr3 = 0, dilation: _IntOr3 = 1, indice_key: str | None = None,
                 bias: bool = False):
        if _triple(stride) != (1, 1, 1) or _triple(dilation) != (1, 1, 1):
            raise ValueError("SubMConv3d supports stride 1 and dilation 1 only")
        super().__init__(in_channels, out_channels, kernel_size, bias, indice_key)

    def forward(self, x: SparseTensor) -> SparseTensor:
        kmap = x.indice_dict.get(self.indice_key) if self.indice_key is not None else None
        if kmap is not None:  # spconv's reuse rule, with its checks
            if not kmap.subm or kmap.ksize != self.kernel_size:
                raise ValueError(f"indice_key {self.indice_key!r} holds a {'subm' if kmap.subm else 'strided'} "
                                 f"map of kernel {kmap.ksize}, this layer is subm {self.kernel_size}")
            if kmap.num_in != x.indices.shape[0] or kmap.in_shape != x.spatial_shape:
                raise ValueError(f"indice_key {self.indice_key!r} was built on another index set")
        else:
            # same kernel on the same index set: reuse even across keys (pairs depend on nothing else)
            kmap = x._maps.get(("subm", self.kernel_size))
            if kmap is None:
                kmap = x._maps[("subm", self.kernel_size)] = subm_map(x, self.kernel_size)
        out = x.replace_features(self._run(x, kmap))
        if self.indice_key is not None and self.indice_key not in x.indice_dict:
            out.indice_dict = {**x.indice_dict, self.indice_key: kmap}
        return out


class SparseConv3d(_SparseConvModule):
    """Strided (regular) sparse conv, spconv's output-site rule (see module doc).

    (N, Ci) on spatial_shape -> (M, Co) on conv_output_shape(...). With an `indice_key`, the map is
    stored so that `SparseInverseConv3d(..., indice_key=key)` can undo it."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: _IntOr3, stride: _IntOr3 = 1,
                 padding: _IntOr3 = 0, *, dilation: _IntOr3 = 1, indice_key: str | None = None,
                 bias: bool = False):
        if _triple(dilation) != (1, 1, 1):
            raise ValueError("SparseConv3d supports dilation 1 only")
        super().__init__(in_channels, out_channels, kernel_size, bias, indice_key)
        self.stride, self.padding = _triple(stride), _triple(padding)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.indice_key is not None and self.indice_key in x.indice_dict:
            raise ValueError(f"indice_key {self.indice_key!r} already exists in this sparse tensor")
        kmap, keys = strided_map(x, self.kernel_size, self.stride, self.padding)
        out = SparseTensor(self._run(x, kmap), kmap.out_indices, kmap.out_shape, x.batch_size)
        out._keys = keys
        kmap.in_keys, kmap.in_maps = x.keys, x._maps  # the inverse conv's output reuses both
        out.indice_dict = dict(x.indice_dict)
        if self.indice_key is not None:
            out.indice_dict[self.indice_key] = kmap
        return out

    def extra_repr(self) -> str:
        return super().extra_repr() + f", stride={self.stride}, padding={self.padding}"


class SparseInverseConv3d(_SparseConvModule):
    """Inverse of the SparseConv3d with the same `indice_key`: (M, Ci) on its output sites -> (N, Co)
    on exactly its input sites (the same indices tensor), through the transposed pairs."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: _IntOr3, indice_key: str, *,
                 bias: bool = False):
        if indice_key is None:
            raise ValueError("SparseInverseConv3d needs the indice_key of a SparseConv3d")
        super().__init__(in_channels, out_channels, kernel_size, bias, indice_key)

    def forward(self, x: SparseTensor) -> SparseTensor:
        fwd = x.indice_dict.get(self.indice_key)
        if fwd is None or fwd.subm:
            raise ValueError(f"no SparseConv3d map under indice_key {self.indice_key!r}")
        if fwd.ksize != self.kernel_size:
            raise ValueError(f"inverse conv kernel {self.kernel_size} != its SparseConv3d's {fwd.ksize}")
        if fwd.num_out != x.indices.shape[0] or fwd.out_shape != x.spatial_shape:
            raise ValueError(f"input is not the output index set of indice_key {self.indice_key!r}")
        kmap = fwd.transposed()
        out = SparseTensor(self._run(x, kmap), fwd.in_indices, fwd.in_shape, x.batch_size)
        out._keys, out._maps = fwd.in_keys, fwd.in_maps
        out.indice_dict = x.indice_dict
        return out


# ---- backends ------------------------------------------------------------------------------------

def _same(t: SparseTensor) -> SparseTensor:
    return t


def _torch_backend() -> SimpleNamespace:
    return SimpleNamespace(name="torch", SubMConv3d=SubMConv3d, SparseConv3d=SparseConv3d,
                           SparseInverseConv3d=SparseInverseConv3d, to_native=_same, from_native=_same)


def _spconv_importable() -> bool:
    try:
        import spconv.pytorch  # noqa: F401
    except (ImportError, OSError, RuntimeError, AttributeError):  # absent, or a wheel that does not fit torch
        return False
    return True


def spconv_cuda_available() -> bool:
    """A CUDA build of spconv is importable and CUDA is available (the `spconv` wheel is CPU only, and
    imports under the same name as `spconv-cu12x`)."""
    if not (torch.cuda.is_available() and _spconv_importable()):
        return False
    try:
        from spconv.cppconstants import CPU_ONLY_BUILD
    except (ImportError, AttributeError):  # a spconv without the flag: not trusted with CUDA tensors
        return False
    return not CPU_ONLY_BUILD


def make_backend(name: str = "auto") -> SimpleNamespace:
    """The layer set of a backend: namespace with `name`, `SubMConv3d`, `SparseConv3d`,
    `SparseInverseConv3d` (same constructor arguments and weight layout in every backend),
    `to_native(SparseTensor)` and `from_native(tensor) -> SparseTensor`.

    "auto": spconv when a CUDA build of it is importable and CUDA is available, else the pure-PyTorch backend (spconv's
    CPU build is wrong with more than one thread and has no backward pass: measured with spconv 2.3.8)"""
    if name == "auto":
        name = "spconv" if spconv_cuda_available() else "torch"
    if name == "torch":
        return _torch_backend()
    if name == "spconv":
        from segprep.model import spconv_backend

        return spconv_backend.backend()
    raise ValueError(f"unknown sparse backend {name!r} (auto, torch, spconv)")
