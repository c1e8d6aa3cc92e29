"""Space-filling-curve serialization of voxel grids (z-order and Hilbert), vectorised bit ops.

All functions take integer grid coordinates ``grid_coord (N, 3) int64 >= 0`` and work on any
device. Bit conventions follow the PTv3 reference:

- z-order: bit ``i`` of x, y, z lands at bit ``3i + 2``, ``3i + 1``, ``3i`` of the key.
- Hilbert: Skilling's transform of the ``depth``-bit coordinates (x is the first axis), read out as
  the interleaved bit string (x most significant) and Gray-decoded.
- ``-trans`` orders swap x and y before encoding.
- The batched code is ``batch << 3·shift_depth | key``.

Both curves are also looked up in tables built once per process and device by the bit loops
themselves (so the keys are the same): a 16-bit spread table for z-order, a table of every cell's
key per Hilbert depth up to :data:`HILBERT_TABLE_MAX_DEPTH`. A small model's step serializes a few
thousand points along four curves at every stage, and the bit loops are ~40 elementwise ops per bit
level: op overhead, not arithmetic, where a lookup is a handful of ops.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from .config import VALID_ORDERS

MAX_DEPTH = 16
"""Largest serialization depth: grid coordinates must be < 2**16 per axis."""

_SPREAD_MASKS = (
    (32, 0x1F00000000FFFF),
    (16, 0x1F0000FF0000FF),
    (8, 0x100F00F00F00F00F),
    (4, 0x10C30C30C30C30C3),
    (2, 0x1249249249249249),
)


#: Hilbert keys of curves up to this depth come from a table of all 8**d cells of each depth d up to
#: it (depth 7: 2.4M cells, 19 MB of int64, built in ~0.6 s once per process and device; depth 6:
#: 0.3M cells, 0.08 s); deeper curves run the bit loop.
HILBERT_TABLE_MAX_DEPTH = 7

_TABLES: dict[tuple[str, str], Tensor] = {}  # (table, device) -> the table


def _spread_bits(v: Tensor) -> Tensor:
    """Insert two zero bits between the low 21 bits of ``v`` (int64): bit i -> bit 3i."""
    v = v & 0x1FFFFF
    for shift, mask in _SPREAD_MASKS:
        v = (v | (v << shift)) & mask
    return v


def _spread_table(device: torch.device) -> Tensor:
    """``_spread_bits`` of every 16-bit value, ``(2**16,) int64``, cached per device."""
    key = ("spread", str(device))
    if key not in _TABLES:
        _TABLES[key] = _spread_bits(torch.arange(1 << MAX_DEPTH, device=device))
    return _TABLES[key]


def _in_range(g: Tensor, bits: int) -> bool:
    """Whether every value of ``g`` is in ``[0, 2**bits)`` (one host sync)."""
    if g.numel() == 0:
        return False
    lo, hi = torch.aminmax(g)
    return int(lo) >= 0 and int(hi) < (1 << bits)


def interleave3(x: Tensor, y: Tensor, z: Tensor) -> Tensor:
    """Morton interleave of three int64 tensors of up to 21 bits each (x most significant)."""
    return (_spread_bits(x) << 2) | (_spread_bits(y) << 1) | _spread_bits(z)


def z_order_encode(grid_coord: Tensor) -> Tensor:
    """Z-order key of ``grid_coord (N, 3) int64`` -> ``(N,) int64``; independent of the depth."""
    g = grid_coord.long()
    if _in_range(g, MAX_DEPTH):  # three lookups instead of the 5-step spread of each axis
        spread = _spread_table(g.device)[g]
        return (spread[:, 0] << 2) | (spread[:, 1] << 1) | spread[:, 2]
    return interleave3(g[:, 0], g[:, 1], g[:, 2])


def bit_length(v: Tensor) -> Tensor:
    """Elementwise ``int.bit_length`` of non-negative int64 values (exact, no float log)."""
    powers = torch.ones(63, dtype=torch.long, device=v.device) << torch.arange(63, device=v.device)
    return (v.long().unsqueeze(-1) >= powers).sum(-1)


def hilbert_encode(grid_coord: Tensor, depth: Tensor | int, max_depth: int | None = None) -> Tensor:
    """Hilbert key of ``grid_coord (N, 3) int64`` with ``depth`` bits per axis -> ``(N,) int64``.

    ``depth`` is an int or a per-point ``(N,) int64`` tensor (points with different depths are
    encoded as if each were alone on a curve of its own depth); ``max_depth`` bounds the tensor's
    values (default :data:`MAX_DEPTH`). Loops run over bit levels and axes (at most 16 x 3), never
    over points.
    """
    g = grid_coord.long()
    n = g.shape[0]
    if isinstance(depth, int):
        depth_t = torch.full((n,), depth, dtype=torch.long, device=g.device)
        max_depth = depth
    else:
        depth_t = depth.long().expand(n)
        max_depth = MAX_DEPTH if max_depth is None else max_depth
    if max_depth <= HILBERT_TABLE_MAX_DEPTH and n > 0 and bool((g >> depth_t[:, None] == 0).all()):
        # every point inside its own curve's cube: look its key up (see _hilbert_table)
        cell = (g[:, 0] << (2 * depth_t)) | (g[:, 1] << depth_t) | g[:, 2]
        first_of_depth = ((1 << (3 * depth_t)) - 1) // 7  # 8**0 + ... + 8**(d-1)
        return _hilbert_table(max_depth, g.device)[first_of_depth + cell]
    return _hilbert_loop(g, depth_t, max_depth)


def _hilbert_table(max_depth: int, device: torch.device) -> Tensor:
    """Keys of every cell of the curves of depth 0..``max_depth`` (at least), concatenated: the key
    of cell ``(x, y, z)`` on the depth-``d`` curve is at ``8**0 + ... + 8**(d-1) + (x << 2d | y << d | z)``.
    Computed by :func:`_hilbert_loop` (so the keys are its keys). A shallower table is a prefix of a
    deeper one, so one table per device is kept and extended when a deeper curve comes."""
    key = ("hilbert", str(device))
    table = _TABLES.get(key, torch.zeros(0, dtype=torch.long, device=device))
    built = 0  # depths the table holds: 8**0 + ... + 8**(built-1) cells
    while table.numel() > ((1 << (3 * built)) - 1) // 7:
        built += 1
    if built <= max_depth:
        parts = [table]
        for d in range(built, max_depth + 1):
            r = torch.arange(1 << d, device=device)
            cells = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
            parts.append(_hilbert_loop(cells, torch.full((len(cells),), d, device=device), d))
        table = _TABLES[key] = torch.cat(parts)
    return table


def _hilbert_loop(g: Tensor, depth_t: Tensor, max_depth: int) -> Tensor:
    """Skilling's transform over the bit levels (see :func:`hilbert_encode`); ``depth_t (N,)``."""
    x = [g[:, 0].clone(), g[:, 1].clone(), g[:, 2].clone()]
    for level in range(max_depth - 1, -1, -1):
        active = depth_t > level  # this bit level exists on the point's curve
        low = (1 << level) - 1  # mask of the bits below this level
        for d in range(3):
            bit_on = ((x[d] >> level) & 1).bool() & active
            # bit on: invert the lower bits of axis 0
            x[0] = torch.where(bit_on, x[0] ^ low, x[0])
            if d == 0:
                continue
            # bit off: exchange the lower bits of axis 0 and axis d
            t = torch.where(active & ~bit_on, (x[0] ^ x[d]) & low, torch.zeros_like(x[0]))
            x[d] = x[d] ^ t
            x[0] = x[0] ^ t
    key = interleave3(x[0], x[1], x[2])
    # Gray -> binary: prefix XOR from the most significant bit.
    shift = 1
    while shift < 64:
        key = key ^ (key >> shift)
        shift *= 2
    return key


def encode(grid_coord: Tensor, order: str, depth: Tensor | int, max_depth: int | None = None) -> Tensor:
    """Key of one curve ``order`` (see :data:`VALID_ORDERS`) without the batch bits; ``depth`` and
    ``max_depth`` as in :func:`hilbert_encode`."""
    if order not in VALID_ORDERS:
        raise ValueError(f"unknown serialization order {order!r}; use one of {VALID_ORDERS}")
    g = grid_coord.long()
    if order.endswith("-trans"):
        g = g[:, [1, 0, 2]]
    if order.startswith("z"):
        return z_order_encode(g)
    return hilbert_encode(g, depth, max_depth)


def serialization_depth(
    grid_coord: Tensor, batch: Tensor, num_samples: int, depth_mode: Literal["per_sample", "batch_global"]
) -> Tensor:
    """Curve depth ``bit_length(max grid_coord + 1)`` per sample, ``(B,) int64``.

    ``per_sample`` takes the max over each sample's own points (batch-invariant); ``batch_global``
    takes it over the whole batch (reference behaviour) and repeats it for every sample.
    Raises ValueError when a depth exceeds :data:`MAX_DEPTH`.
    """
    per_point_max = grid_coord.long().amax(dim=1)
    if depth_mode == "batch_global":
        depth = bit_length(per_point_max.max() + 1).expand(num_samples).clone()
    elif depth_mode == "per_sample":
        sample_max = torch.zeros(num_samples, dtype=torch.long, device=grid_coord.device)
        sample_max = sample_max.scatter_reduce(0, batch, per_point_max, "amax", include_self=True)
        depth = bit_length(sample_max + 1)
    else:
        raise ValueError(f"depth_mode must be 'per_sample' or 'batch_global', got {depth_mode!r}")
    if int(depth.max()) > MAX_DEPTH:
        raise ValueError(
            f"grid coordinates up to {int(per_point_max.max())} need a serialization depth of "
            f"{int(depth.max())} bits but at most {MAX_DEPTH} are supported (grid coords < 2**16); "
            "increase grid_size or crop the cloud to the workspace"
        )
    return depth


def serialize(
    grid_coord: Tensor,
    batch: Tensor,
    num_samples: int,
    orders: tuple[str, ...],
    depth_mode: Literal["per_sample", "batch_global"] = "per_sample",
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Serialize a packed batch along each curve in ``orders``.

    Args:
        grid_coord: (N, 3) int64 voxel coordinates, >= 0, one point per voxel per sample.
        batch: (N,) int64 sample index of each point (non-decreasing).
        num_samples: B.
        orders: curve names, e.g. ``("z", "z-trans", "hilbert", "hilbert-trans")``.
        depth_mode: ``per_sample`` (batch-invariant) or ``batch_global`` (reference-exact).

    Returns:
        code (n_orders, N) int64 ``batch << 3·D | key`` with D the largest sample depth (equal to the
        reference's batch-global depth), order (n_orders, N) = argsort(code), inverse (n_orders, N)
        with ``order[o, inverse[o, i]] == i``, depth (B,) int64 per-sample curve depth.
    """
    if 3 * MAX_DEPTH + int(num_samples).bit_length() > 63:
        raise ValueError(f"batch of {num_samples} samples is too large for 64-bit codes; split the batch")
    depth = serialization_depth(grid_coord, batch, num_samples, depth_mode)
    max_depth = int(depth.max())
    point_depth = depth[batch]
    batch_bits = batch.long() << (3 * max_depth)
    codes = torch.stack([batch_bits | encode(grid_coord, o, point_depth, max_depth) for o in orders])
    order = torch.argsort(codes, dim=1)
    inverse = torch.empty_like(order)
    ar = torch.arange(order.shape[1], device=order.device).expand_as(order)
    inverse.scatter_(1, order, ar)
    return codes, order, inverse, depth
