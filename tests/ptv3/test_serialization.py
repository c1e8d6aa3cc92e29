"""Space-filling curves: reference bit layout, Hilbert locality, per-sample depth, batch bits."""

from __future__ import annotations

import pytest
import torch

from pointact.ptv3 import encode, hilbert_encode, serialize, z_order_encode
from pointact.ptv3.serialization import bit_length


def _cube(depth: int) -> torch.Tensor:
    r = torch.arange(1 << depth)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)


def test_z_order_matches_bitwise_definition() -> None:
    g = torch.randint(0, 1 << 16, (200, 3))
    key = z_order_encode(g)
    expected = torch.zeros(200, dtype=torch.long)
    for i in range(16):
        expected |= ((g[:, 0] >> i) & 1) << (3 * i + 2)
        expected |= ((g[:, 1] >> i) & 1) << (3 * i + 1)
        expected |= ((g[:, 2] >> i) & 1) << (3 * i)
    assert torch.equal(key, expected)


@pytest.mark.parametrize("depth", [1, 2, 3, 4])
def test_hilbert_is_a_continuous_bijection(depth: int) -> None:
    cells = _cube(depth)
    key = hilbert_encode(cells, depth)
    assert torch.equal(torch.sort(key).values, torch.arange(8**depth))
    path = cells[torch.argsort(key)]
    steps = (path[1:] - path[:-1]).abs().sum(1)
    assert bool((steps == 1).all()), "consecutive Hilbert cells must be face neighbours"
    assert path[0].tolist() == [0, 0, 0]


def test_z_order_is_not_continuous() -> None:
    """Sanity check that the locality test above can fail."""
    cells = _cube(2)
    path = cells[torch.argsort(z_order_encode(cells))]
    assert bool(((path[1:] - path[:-1]).abs().sum(1) > 1).any())


def test_hilbert_per_point_depth_equals_separate_encodings() -> None:
    g3 = torch.randint(0, 8, (50, 3))
    g5 = torch.randint(0, 32, (60, 3))
    depth = torch.cat([torch.full((50,), 3), torch.full((60,), 5)])
    mixed = hilbert_encode(torch.cat([g3, g5]), depth)
    assert torch.equal(mixed[:50], hilbert_encode(g3, 3))
    assert torch.equal(mixed[50:], hilbert_encode(g5, 5))
    assert not torch.equal(hilbert_encode(g3, 3), hilbert_encode(g3, 5))


def test_trans_orders_swap_x_and_y() -> None:
    g = torch.randint(0, 64, (100, 3))
    for name in ("z", "hilbert"):
        assert torch.equal(encode(g, f"{name}-trans", 6), encode(g[:, [1, 0, 2]], name, 6))
    with pytest.raises(ValueError, match="unknown serialization order"):
        encode(g, "peano", 6)


def test_bit_length_exact() -> None:
    v = torch.tensor([0, 1, 2, 3, 4, 255, 256, (1 << 40) - 1, 1 << 40])
    assert bit_length(v).tolist() == [int(x).bit_length() for x in v.tolist()]


def _unique_cells(n: int, size: int) -> torch.Tensor:
    flat = torch.randperm(size**3)[:n]
    return torch.stack([flat // (size * size), (flat // size) % size, flat % size], 1)


def _two_samples():
    small = _unique_cells(40, 6)
    big = _unique_cells(80, 200)
    grid = torch.cat([small, big])
    batch = torch.cat([torch.zeros(40, dtype=torch.long), torch.ones(80, dtype=torch.long)])
    return small, grid, batch


def test_serialize_order_inverse_and_batch_bits() -> None:
    _, grid, batch = _two_samples()
    orders = ("z", "z-trans", "hilbert", "hilbert-trans")
    code, order, inverse, depth = serialize(grid, batch, 2, orders, "per_sample")
    assert code.shape == order.shape == inverse.shape == (4, 120)
    ar = torch.arange(120)
    for o in range(4):
        assert torch.equal(order[o][inverse[o]], ar)
        assert bool((code[o][order[o]].diff() > 0).all())
        assert bool((batch[order[o]].diff() >= 0).all()), "curve order must keep samples contiguous"
    assert depth.tolist() == [bit_length(grid[:40].max() + 1).item(), bit_length(grid[40:].max() + 1).item()]


def test_per_sample_depth_is_batch_invariant_but_batch_global_is_not() -> None:
    small, grid, batch = _two_samples()
    alone = serialize(small, torch.zeros(40, dtype=torch.long), 1, ("hilbert",), "per_sample")[1][0]
    mixed = serialize(grid, batch, 2, ("hilbert",), "per_sample")[1][0][:40]
    assert torch.equal(mixed, alone)
    mixed_global = serialize(grid, batch, 2, ("hilbert",), "batch_global")[1][0][:40]
    assert not torch.equal(mixed_global, alone)


def test_too_large_grid_raises() -> None:
    grid = torch.tensor([[0, 0, 0], [1 << 16, 3, 3]])
    with pytest.raises(ValueError, match="serialization depth"):
        serialize(grid, torch.zeros(2, dtype=torch.long), 1, ("z",))


def test_lookup_tables_give_the_bit_loops_keys() -> None:
    """z-order and Hilbert keys come from tables built by the bit loops: the same keys for per-point
    depths up to the table depth; deeper curves and points outside their cube run the loop itself."""
    from pointact.ptv3 import serialization as ser

    gen = torch.Generator().manual_seed(0)
    top = ser.HILBERT_TABLE_MAX_DEPTH
    depth = torch.randint(1, top + 1, (4000,), generator=gen)
    g = (torch.rand(4000, 3, generator=gen) * (1 << depth)[:, None]).long()
    g[:8] = (1 << depth[:8, None]) - 1  # the far corner of each cube
    assert torch.equal(hilbert_encode(g, depth, top), ser._hilbert_loop(g, depth, top))
    table = ser._TABLES.get(("hilbert", "cpu"))
    assert table is not None and table.numel() == (8 ** (top + 1) - 1) // 7, "the table path was not taken"
    for d in (1, 5):
        cube = _cube(d)
        assert torch.equal(hilbert_encode(cube, d), ser._hilbert_loop(cube, torch.full((len(cube),), d), d))
    outside = g.clone()
    outside[0, 1] = 1 << int(depth[0])  # one coordinate beyond its curve's cube
    assert torch.equal(hilbert_encode(outside, depth, top), ser._hilbert_loop(outside, depth, top))
    deep = torch.randint(0, 1 << 12, (500, 3), generator=gen)
    assert torch.equal(hilbert_encode(deep, 12), ser._hilbert_loop(deep, torch.full((500,), 12), 12))

    for bits in (16, 21):  # the spread table covers 16 bits; wider coordinates are spread bit by bit
        g = torch.randint(0, 1 << bits, (3000, 3), generator=gen)
        assert torch.equal(z_order_encode(g), ser.interleave3(g[:, 0], g[:, 1], g[:, 2]))
