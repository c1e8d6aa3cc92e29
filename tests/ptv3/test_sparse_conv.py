"""Submanifold 3x3x3 convolution: dense conv3d reference, batch separation, gradcheck, autocast."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pointact.ptv3 import SubMConv3d, neighbor_table, submconv3d


def _sparse_grid(n: int, size: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    flat = torch.randperm(size**3, generator=g)[:n]
    return torch.stack([flat // (size * size), (flat // size) % size, flat % size], 1)


def _dense_reference(grid, feat, weight, bias, size):
    c_in = feat.shape[1]
    dense = torch.zeros(1, c_in, size, size, size, dtype=feat.dtype)
    dense[0, :, grid[:, 0], grid[:, 1], grid[:, 2]] = feat.t()
    out = F.conv3d(dense, weight.permute(0, 4, 1, 2, 3), bias, padding=1)
    return out[0, :, grid[:, 0], grid[:, 1], grid[:, 2]].t()


def test_matches_dense_conv3d_at_active_sites() -> None:
    grid = _sparse_grid(150, 8, 0)
    feat = torch.randn(150, 5, dtype=torch.float64)
    conv = SubMConv3d(5, 7).double()
    nbr = neighbor_table(grid, torch.zeros(150, dtype=torch.long))
    out = conv(feat, nbr)
    ref = _dense_reference(grid, feat, conv.weight, conv.bias, 8)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


def test_samples_do_not_mix() -> None:
    grid = _sparse_grid(80, 6, 1)
    both = torch.cat([grid, grid])
    batch = torch.cat([torch.zeros(80, dtype=torch.long), torch.ones(80, dtype=torch.long)])
    feat = torch.randn(160, 4)
    conv = SubMConv3d(4, 4)
    out = conv(feat, neighbor_table(both, batch))
    alone = conv(feat[80:], neighbor_table(grid, torch.zeros(80, dtype=torch.long)))
    torch.testing.assert_close(out[80:], alone)


def test_neighbor_table_is_symmetric_and_centred() -> None:
    grid = _sparse_grid(200, 7, 2)
    nbr = neighbor_table(grid, torch.zeros(200, dtype=torch.long))
    n = grid.shape[0]
    assert torch.equal(nbr[:, 13], torch.arange(n)), "offset (0,0,0) is the point itself"
    rows, ks = torch.nonzero(nbr < n, as_tuple=True)
    assert torch.equal(nbr[nbr[rows, ks], 26 - ks], rows)
    delta = grid[nbr[rows, ks]] - grid[rows]
    expected = torch.stack([ks // 9 - 1, (ks // 3) % 3 - 1, ks % 3 - 1], 1)
    assert torch.equal(delta, expected)


def test_dense_grid_and_sorted_keys_give_the_same_neighbor_table(monkeypatch) -> None:
    """The dense-grid lookup (small bounding boxes) and the sorted-key search build the same table,
    over several samples with empty and one-point samples in between; the dense one is the default
    at these sizes."""
    from pointact.ptv3 import structure

    gen = torch.Generator().manual_seed(5)
    parts, batch = [], []
    for b, (n, size) in enumerate([(300, 9), (0, 1), (1, 1), (120, 30), (0, 1), (50, 4)]):
        if n:
            parts.append(_sparse_grid(n, size, 10 + b) + torch.randint(0, 3, (1, 3), generator=gen))
            batch.append(torch.full((n,), b))
    grid, batch = torch.cat(parts), torch.cat(batch)

    def boom(*args, **kwargs):
        raise AssertionError("the sorted-key search ran")

    with monkeypatch.context() as m:
        m.setattr(torch, "searchsorted", boom)
        dense = neighbor_table(grid, batch)
    monkeypatch.setattr(structure, "NEIGHBOR_DENSE_MAX_CELLS", 0)
    searched = neighbor_table(grid, batch)
    assert dense.dtype == searched.dtype == torch.long
    assert torch.equal(dense, searched)
    assert int((dense < len(grid)).sum()) > 2 * len(grid), "neighbours were found, not only the centres"
    assert neighbor_table(grid[:0], batch[:0]).shape == (0, 27)


def test_gradcheck_float64() -> None:
    grid = _sparse_grid(30, 4, 3)
    nbr = neighbor_table(grid, torch.zeros(30, dtype=torch.long))
    feat = torch.randn(30, 3, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 3, 3, 3, 3, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w, b: submconv3d(f, w, nbr, b), (feat, weight, bias))


def test_autocast_bf16_close_to_fp32() -> None:
    grid = _sparse_grid(100, 6, 4)
    nbr = neighbor_table(grid, torch.zeros(100, dtype=torch.long))
    feat = torch.randn(100, 16)
    conv = SubMConv3d(16, 16)
    ref = conv(feat, nbr)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(feat, nbr)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, rtol=0.05, atol=0.05)


def _pair_case(n: int, size: int, seed: int, c_in: int, c_out: int, dtype=torch.float32):
    from pointact.ptv3.sparse_conv import _neighbor_pairs

    grid = _sparse_grid(n, size, seed)
    batch = (torch.arange(n) >= n // 3).long()
    nbr = neighbor_table(grid, batch)
    assert _neighbor_pairs(nbr).sparse, "the case must take the pair path"
    gen = torch.Generator().manual_seed(seed)
    feat = torch.randn(n, c_in, generator=gen, dtype=dtype)
    weight = torch.randn(c_out, 3, 3, 3, c_in, generator=gen, dtype=dtype)
    bias = torch.randn(c_out, generator=gen, dtype=dtype)
    return nbr, feat, weight, bias


def _values_and_grads(fn, feat, weight, bias, grad_out, feat_grad: bool = True):
    feat = feat.clone().requires_grad_(feat_grad)
    weight = weight.clone().requires_grad_(True)
    bias = bias.clone().requires_grad_(True)
    out = fn(feat, weight, bias)
    out.backward(grad_out)
    return out.detach(), (feat.grad if feat_grad else None), weight.grad, bias.grad


def test_pair_path_matches_gather_gemm_values_and_gradients() -> None:
    """The pair-path autograd Function (CPU float32) vs the single gather-GEMM: outputs, input,
    weight and bias gradients, with some kernel offsets empty (a sparse 8^3 grid)."""
    from pointact.ptv3.sparse_conv import _neighbor_pairs, _SubMConv3dFunction

    nbr, feat, weight, bias = _pair_case(120, 8, 5, 6, 7)
    assert _neighbor_pairs(nbr).spans, "some neighbour pairs exist"
    grad_out = torch.randn(120, 7, generator=torch.Generator().manual_seed(1))

    def dense(f, w, b):
        return _SubMConv3dFunction.apply(f, w.reshape(7, 27, 6), nbr) + b

    def pairs(f, w, b):
        return submconv3d(f, w, nbr, b)

    for feat_grad in (True, False):
        ref = _values_and_grads(dense, feat, weight, bias, grad_out, feat_grad)
        got = _values_and_grads(pairs, feat, weight, bias, grad_out, feat_grad)
        for a, b in zip(got, ref):
            if b is None:
                assert a is None
            else:
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        assert got[2].is_contiguous() and got[2].shape == weight.shape


def test_pair_path_empty_offsets_get_zero_weight_gradient() -> None:
    from pointact.ptv3.sparse_conv import _neighbor_pairs

    nbr, feat, weight, bias = _pair_case(20, 9, 6, 3, 2)  # very sparse: most offsets have no pair
    pairs = _neighbor_pairs(nbr)
    assert pairs.empty
    weight.requires_grad_(True)
    submconv3d(feat, weight, nbr, bias).sum().backward()
    grad = weight.grad.reshape(2, 27, 3)
    for k in pairs.empty:
        assert torch.count_nonzero(grad[:, k]) == 0


def test_pair_path_gradcheck_float64() -> None:
    nbr, feat, weight, bias = _pair_case(40, 5, 7, 3, 2, dtype=torch.float64)
    args = tuple(t.clone().requires_grad_(True) for t in (feat, weight, bias))
    assert torch.autograd.gradcheck(lambda f, w, b: submconv3d(f, w, nbr, b), args)
