"""Sparse convolutions against dense torch convolutions (and spconv where it is installed)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from segprep.model.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseTensor,
    SubMConv3d,
    conv_output_shape,
    linear_key,
    make_backend,
    sparse_conv,
    strided_map,
    subm_map,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

KERNELS = [(1, 3, 3), (3, 1, 3), (3, 3, 1), (3, 1, 1), (1, 3, 1), (1, 1, 3), (3, 3, 3)]
SHAPE = (9, 8, 6)



def random_sparse(channels=5, shape=SHAPE, batch=2, density=0.25, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(batch, *shape, generator=g) < density
    ind = occ.nonzero().to(torch.int32)
    ind = ind[torch.randperm(len(ind), generator=g)]  # from_coords must sort
    feats = torch.randn(len(ind), channels, generator=g, dtype=dtype)
    return SparseTensor.from_coords(feats, ind, shape, batch)


def torch_weight(w):
    """(out, k0, k1, k2, in) -> conv3d's (out, in, k0, k1, k2)."""
    return w.permute(0, 4, 1, 2, 3)


def at_sites(dense, indices):
    """(B, C, D0, D1, D2) -> (N, C) at the given sites."""
    i = indices.long()
    return dense[i[:, 0], :, i[:, 1], i[:, 2], i[:, 3]]


def seeded(module, seed=1):
    torch.manual_seed(seed)
    module.reset_parameters()
    if module.bias is not None:
        torch.nn.init.normal_(module.bias)
    return module


# ---- container -------------------------------------------------------------------------------------

def test_container_sorted_lookup_dense():
    x = random_sparse()
    x.check()
    assert x.indices.dtype == torch.int32 and x.spatial_shape == SHAPE
    assert torch.equal(x.keys, linear_key(x.indices, SHAPE))
    rows = x.lookup(x.indices.flip(0))
    assert torch.equal(rows, torch.arange(len(x.indices) - 1, -1, -1))
    absent = torch.tensor([[0, -1, 0, 0], [0, SHAPE[0], 0, 0], [2, 0, 0, 0]])
    assert x.lookup(absent).tolist() == [-1, -1, -1]
    d = x.dense()
    assert d.shape == (2, 5, *SHAPE)
    assert torch.equal(at_sites(d, x.indices), x.features)
    y = x.replace_features(x.features * 2)
    assert y.indices is x.indices and y.replace_feature is not None
    with pytest.raises(ValueError):
        SparseTensor.from_coords(torch.zeros(2, 1), torch.zeros(2, 4, dtype=torch.int32), SHAPE, 1)


# ---- against dense convolutions --------------------------------------------------------------------

@pytest.mark.parametrize("ksize", KERNELS)
def test_subm_matches_dense(ksize):
    x = random_sparse()
    conv = seeded(SubMConv3d(5, 4, ksize, bias=True))
    y = conv(x)
    assert torch.equal(y.indices, x.indices) and y.spatial_shape == SHAPE
    ref = F.conv3d(x.dense(), torch_weight(conv.weight), conv.bias, padding=[k // 2 for k in ksize])
    torch.testing.assert_close(y.features, at_sites(ref, x.indices), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("ksize,stride,padding", [(3, 2, 1), (3, (2, 2, 1), 1), ((1, 3, 3), 2, (0, 1, 1)),
                                                  (2, 2, 0), ((3, 1, 3), (1, 2, 2), 0)])
def test_strided_matches_dense(ksize, stride, padding):
    x = random_sparse(density=0.15)
    conv = seeded(SparseConv3d(5, 3, ksize, stride, padding, bias=False))
    y = conv(x)
    y.check()
    ks = conv.kernel_size
    ref = F.conv3d(x.dense(), torch_weight(conv.weight), stride=conv.stride, padding=conv.padding)
    assert y.spatial_shape == tuple(ref.shape[2:]) == conv_output_shape(SHAPE, ks, conv.stride, conv.padding)
    # output sites: every site whose receptive field holds an input site (spconv's rule)
    mask = torch.zeros(x.batch_size, 1, *SHAPE)
    i = x.indices.long()
    mask[i[:, 0], 0, i[:, 1], i[:, 2], i[:, 3]] = 1
    occ = F.conv3d(mask, torch.ones(1, 1, *ks), stride=conv.stride, padding=conv.padding)
    expected = occ[:, 0].nonzero().to(torch.int32)
    assert torch.equal(y.indices, expected)
    torch.testing.assert_close(y.dense(), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("stride", [2, (2, 2, 1)])
def test_inverse_restores_sites_and_matches_conv_transpose(stride):
    x = random_sparse(density=0.2)
    down = seeded(SparseConv3d(5, 6, 3, stride, 1, indice_key="d"))
    up = seeded(SparseInverseConv3d(6, 4, 3, indice_key="d", bias=True), seed=2)
    y = down(x)
    y = y.replace_features(torch.randn(y.features.shape, generator=torch.Generator().manual_seed(3)))
    z = up(y)
    assert z.indices is x.indices and z.spatial_shape == SHAPE
    s, p = down.stride, down.padding
    out_pad = [d - ((m - 1) * si - 2 * pi + 3) for d, m, si, pi in zip(SHAPE, y.spatial_shape, s, p)]
    ref = F.conv_transpose3d(y.dense(), up.weight.permute(4, 0, 1, 2, 3), up.bias, stride=s, padding=p,
                             output_padding=out_pad)
    torch.testing.assert_close(z.features, at_sites(ref, x.indices), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError):
        SparseInverseConv3d(6, 4, (1, 3, 3), indice_key="d")(y)  # kernel differs from its conv's
    with pytest.raises(ValueError):
        up(x)  # not the output index set of "d"


@pytest.mark.parametrize("kind", ["subm", "strided", "inverse"])
def test_gradients_match_dense(kind):
    x = random_sparse(density=0.2)
    g = torch.Generator().manual_seed(5)
    if kind == "subm":
        conv = seeded(SubMConv3d(5, 4, (3, 1, 3)))
        dense_kw = {"padding": (1, 0, 1)}
    elif kind == "strided":
        conv = seeded(SparseConv3d(5, 4, 3, 2, 1))
        dense_kw = {"stride": 2, "padding": 1}
    else:
        y = SparseConv3d(5, 5, 3, (2, 2, 1), 1, indice_key="k")(x)
        x = y.replace_features(torch.randn(y.features.shape, generator=g))
        conv = seeded(SparseInverseConv3d(5, 4, 3, indice_key="k"))
        out_pad = [d - ((m - 1) * s - 2 + 3) for d, m, s in zip(SHAPE, x.spatial_shape, (2, 2, 1))]
        dense_kw = {"stride": (2, 2, 1), "padding": 1, "output_padding": out_pad}
    feats = x.features.clone().requires_grad_(True)
    y = conv(x.replace_features(feats))
    r = torch.randn(y.features.shape, generator=g)
    (y.features * r).sum().backward()

    dense_in = x.dense().requires_grad_(True)
    w = conv.weight.detach().clone().requires_grad_(True)
    if kind == "inverse":
        ref = F.conv_transpose3d(dense_in, w.permute(4, 0, 1, 2, 3), **dense_kw)
    else:
        ref = F.conv3d(dense_in, torch_weight(w), **dense_kw)
    (at_sites(ref, y.indices) * r).sum().backward()
    torch.testing.assert_close(feats.grad, at_sites(dense_in.grad, x.indices), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(conv.weight.grad, w.grad, atol=1e-5, rtol=1e-5)


def test_gradcheck_float64():
    x = random_sparse(channels=2, shape=(5, 4, 3), density=0.4, dtype=torch.float64)
    subm = subm_map(x, (1, 3, 3))
    down, _ = strided_map(x, (3, 3, 3), (2, 2, 1), (1, 1, 1))
    g = torch.Generator().manual_seed(0)
    shapes = [(2, 1, 3, 3, 2), (3, 3, 3, 3, 2), (2, 3, 3, 3, 3)]
    inputs = [x.features.clone().requires_grad_(True)] + [
        torch.randn(s, generator=g, dtype=torch.float64, requires_grad=True) for s in shapes]

    def net(f, w1, w2, w3):  # subm -> strided -> inverse (transposed pairs)
        return sparse_conv(sparse_conv(sparse_conv(f, w1, subm), w2, down), w3, down.transposed())

    assert torch.autograd.gradcheck(net, inputs)


# ---- threads, caching, AMP ---------------------------------------------------------------------------

def _fwd_bwd(layers, x):
    for m in layers:
        m.zero_grad(set_to_none=True)
    feats = x.features.clone().requires_grad_(True)
    t = x.replace_features(feats)
    for m in layers:
        t = m(t)
    (t.features * torch.linspace(-1, 1, t.features.numel()).view_as(t.features)).square().sum().backward()
    return [t.features.detach(), feats.grad] + [m.weight.grad for m in layers]


def test_identical_with_one_and_two_threads():
    x = random_sparse(channels=16, shape=(24, 20, 10), density=0.3)
    torch.manual_seed(0)
    layers = [SubMConv3d(16, 32, 3), SparseConv3d(32, 32, 3, 2, 1, indice_key="a"),
              SubMConv3d(32, 32, (1, 3, 3)), SparseInverseConv3d(32, 16, 3, indice_key="a")]
    one = _fwd_bwd(layers, x)
    torch.set_num_threads(2)
    try:
        two = _fwd_bwd(layers, x)
    finally:
        torch.set_num_threads(1)
    for a, b in zip(one, two):
        assert torch.equal(a, b)


def test_pair_maps_are_cached_and_checked():
    x = random_sparse()
    a = SubMConv3d(5, 5, (1, 3, 3), indice_key="s")
    b = SubMConv3d(5, 5, (1, 3, 3), indice_key="s")
    c = SubMConv3d(5, 5, (1, 3, 3))  # same kernel, no key: shares the index set's map
    ya = a(x)
    yb = b(ya)
    assert yb.indice_dict["s"] is ya.indice_dict["s"]
    assert c(yb).indice_dict["s"] is ya.indice_dict["s"] and len(x._maps) == 1
    with pytest.raises(ValueError):
        SubMConv3d(5, 5, (3, 1, 3), indice_key="s")(ya)
    down = SparseConv3d(5, 5, 3, 2, 1, indice_key="p")
    y = down(ya)
    with pytest.raises(ValueError):
        SparseConv3d(5, 5, 3, 2, 1, indice_key="p")(y)  # key already used on this path
    # the inverse conv's output is the original index set and shares its cached maps
    z = SparseInverseConv3d(5, 5, 3, indice_key="p")(y)
    assert z._maps is x._maps and torch.equal(z.keys, x.keys)


def test_no_wrap_in_phi():
    """A voxel at j = 0 does not see one at j = D1 - 1 (no periodic padding, as in Cylinder3D)."""
    ind = torch.tensor([[0, 2, 0, 1], [0, 2, SHAPE[1] - 1, 1]], dtype=torch.int32)
    x = SparseTensor.from_coords(torch.tensor([[1.0], [10.0]]), ind, SHAPE, 1)
    conv = SubMConv3d(1, 1, (1, 3, 1))
    torch.nn.init.ones_(conv.weight)
    assert conv(x).features.flatten().tolist() == [1.0, 10.0]


def test_autocast_bfloat16():
    x = random_sparse(channels=8)
    conv = seeded(SubMConv3d(8, 8, 3))
    ref = conv(x).features
    feats = x.features.clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv(x.replace_features(feats)).features
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y.float(), ref, atol=0.1, rtol=0.05)
    y.float().sum().backward()
    assert feats.grad.dtype == torch.float32 and conv.weight.grad.dtype == torch.float32


def test_make_backend():
    bk = make_backend("torch")
    assert bk.name == "torch" and bk.SubMConv3d is SubMConv3d
    if not torch.cuda.is_available():
        assert make_backend("auto").name == "torch"
    with pytest.raises(ValueError):
        make_backend("minkowski")


# ---- against spconv (forward only, one thread: its CPU build is wrong with more and has no backward) ----

@pytest.fixture
def spconv_one_thread():
    pytest.importorskip("spconv.pytorch")
    return make_backend("spconv")  # one thread: conftest.py


def _to_spconv(bk, mine):
    """Build the spconv twin of one of our layers and load our state dict into it (same layout)."""
    m = mine
    if isinstance(m, SubMConv3d):
        twin = bk.SubMConv3d(m.in_channels, m.out_channels, m.kernel_size, indice_key=m.indice_key,
                             bias=m.bias is not None)
    elif isinstance(m, SparseConv3d):
        twin = bk.SparseConv3d(m.in_channels, m.out_channels, m.kernel_size, m.stride, m.padding,
                               indice_key=m.indice_key, bias=m.bias is not None)
    else:
        twin = bk.SparseInverseConv3d(m.in_channels, m.out_channels, m.kernel_size, m.indice_key,
                                      bias=m.bias is not None)
    assert twin.weight.shape == m.weight.shape
    twin.load_state_dict(m.state_dict())
    return twin


@pytest.mark.parametrize("ksize", KERNELS)
def test_subm_matches_spconv(spconv_one_thread, ksize):
    bk = spconv_one_thread
    x = random_sparse()
    mine = seeded(SubMConv3d(5, 4, ksize, indice_key="k", bias=True))
    twin = _to_spconv(bk, mine)
    with torch.no_grad():
        ours, theirs = mine(x), bk.from_native(twin(bk.to_native(x)))
    assert torch.equal(theirs.indices, ours.indices)
    torch.testing.assert_close(theirs.features, ours.features, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("stride", [2, (2, 2, 1)])
def test_strided_and_inverse_match_spconv(spconv_one_thread, stride):
    bk = spconv_one_thread
    x = random_sparse(density=0.2)
    layers = [seeded(SubMConv3d(5, 6, (3, 1, 3), indice_key="a")),
              seeded(SparseConv3d(6, 6, 3, stride, 1, indice_key="p"), seed=2),
              seeded(SubMConv3d(6, 6, 3, indice_key="b"), seed=3),
              seeded(SparseInverseConv3d(6, 4, 3, "p"), seed=4)]
    twins = [_to_spconv(bk, m) for m in layers]
    with torch.no_grad():
        t, n = x, bk.to_native(x)
        for m, tw in zip(layers, twins):
            t, n = m(t), tw(n)
            theirs = bk.from_native(n)
            assert torch.equal(theirs.indices, t.indices) and theirs.spatial_shape == t.spatial_shape
            torch.testing.assert_close(theirs.features, t.features, atol=1e-5, rtol=1e-5)


def test_spconv_refuses_cpu_with_threads(spconv_one_thread):
    torch.set_num_threads(2)
    try:
        with pytest.raises(RuntimeError):
            spconv_one_thread.to_native(random_sparse())
    finally:
        torch.set_num_threads(1)
