"""The packed point batch (:class:`Point`) and the geometry caches built on it.

A batch of B clouds is stored as all points concatenated, ``(N_total, ...)``, plus cumulative
counts ``offset (B,) int64``: sample ``b`` owns rows ``offset[b-1]:offset[b]`` (``offset[-1] == N``).
Geometry-derived tables (3x3x3 neighbour table, attention patch layouts) are cached on the point
and shared by every copy made with :meth:`Point.with_feat`, so each is built once per stage.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .serialization import MAX_DEPTH

__all__ = [
    "PatchLayout",
    "Point",
    "QueryTrim",
    "batch_to_offset",
    "compute_grid_coord",
    "grid_sample",
    "neighbor_table",
    "offset_to_batch",
    "patch_partition",
]


def offset_to_batch(offset: Tensor, num_points: int | None = None) -> Tensor:
    """``offset (B,)`` cumulative counts -> ``batch (N,) int64`` sample index of each row."""
    counts = torch.diff(offset, prepend=offset.new_zeros(1))
    return torch.repeat_interleave(
        torch.arange(offset.shape[0], device=offset.device), counts, output_size=num_points
    )


def batch_to_offset(batch: Tensor, num_samples: int) -> Tensor:
    """``batch (N,)`` non-decreasing sample indices -> ``offset (B,) int64`` cumulative counts."""
    return torch.cumsum(torch.bincount(batch, minlength=num_samples), dim=0)


def compute_grid_coord(coord: Tensor, batch: Tensor, num_samples: int, grid_size: float) -> Tensor:
    """Voxel coordinates ``floor(coord / grid_size) - per-sample min`` -> ``(N, 3) int64``.

    The division runs in float64 (like the reference's numpy ``GridSample``).
    """
    g = torch.floor(coord.double() / grid_size).long()
    mins = torch.full((num_samples, 3), torch.iinfo(torch.long).max, dtype=torch.long, device=g.device)
    mins = mins.scatter_reduce(0, batch[:, None].expand(-1, 3), g, "amin", include_self=True)
    return g - mins[batch]


def _voxel_keys(grid_coord: Tensor, batch: Tensor) -> Tensor:
    """Unique int64 key per (sample, voxel); coordinates are shifted by +1 so that neighbour
    queries at -1 stay representable. 17 bits per axis, 12 bits of batch."""
    g = grid_coord.long() + 1
    return (batch.long() << 51) | (g[:, 0] << 34) | (g[:, 1] << 17) | g[:, 2]


def grid_sample(
    coord: Tensor, offset: Tensor, grid_size: float
) -> tuple[Tensor, Tensor]:
    """Keep one point per voxel of size ``grid_size`` per sample (the first in row order).

    Args:
        coord: (N, 3) float, metres.
        offset: (B,) int64 cumulative counts.
        grid_size: voxel edge in metres.

    Returns:
        index (M,) int64 rows to keep (sorted, so each sample's points stay contiguous) and the new
        offset (B,) int64. Apply ``index`` to ``coord``, ``feat`` and anything else per point.
    """
    batch = offset_to_batch(offset, coord.shape[0])
    grid = compute_grid_coord(coord, batch, offset.shape[0], grid_size)
    keys = _voxel_keys(grid, batch)
    _, inverse = torch.unique(keys, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), coord.shape[0], dtype=torch.long, device=coord.device)
    rows = torch.arange(coord.shape[0], device=coord.device)
    first = first.scatter_reduce(0, inverse, rows, "amin", include_self=True)
    index = torch.sort(first).values
    return index, batch_to_offset(batch[index], offset.shape[0])


#: Neighbour tables look the voxels up in a dense grid over the batch's bounding box (one int32 per
#: cell) when it has at most this many cells per point ...
NEIGHBOR_DENSE_CELLS_PER_POINT = 1024
#: ... and at most this many cells in all (64 MB); sparser or larger batches sort their voxel keys
#: and binary-search them. The table is the same either way; the dense grid is ~2.5x faster at the
#: demo's sizes (three stages of 16 clouds, 3880 / 3055 / 1640 points: 8.4 -> 3.4 ms, 1 thread).
NEIGHBOR_DENSE_MAX_CELLS = 1 << 24


def _neighbor_deltas(device: torch.device) -> Tensor:
    """The 27 offsets ``(a - 1, b - 1, c - 1)`` in table order, ``(27, 3)`` int64."""
    r = torch.arange(-1, 2, device=device)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(27, 3)


def neighbor_table(grid_coord: Tensor, batch: Tensor) -> Tensor:
    """3x3x3 neighbour table of a submanifold convolution.

    Args:
        grid_coord: (N, 3) int64 voxel coordinates, one point per voxel per sample.
        batch: (N,) int64 sample of each point.

    Returns:
        (N, 27) int64: entry ``[i, 9a + 3b + c]`` is the row of the same sample's point at voxel
        ``grid_coord[i] + (a - 1, b - 1, c - 1)``, or ``N`` (an appended zero row) if that voxel
        is empty. Built from a dense voxel grid where it is small (:data:`NEIGHBOR_DENSE_CELLS_PER_POINT`),
        else from sorted keys + ``searchsorted``; the relation is symmetric:
        ``table[i, k] == j`` iff ``table[j, 26 - k] == i``.
    """
    n = grid_coord.shape[0]
    if n > 0:
        g = grid_coord.long() + 1  # one empty cell below each axis ...
        dx, dy, dz, samples = torch.cat([g.amax(0) + 2, batch.long().amax().reshape(1) + 1]).tolist()  # ... and above
        cells = samples * dx * dy * dz
        if cells <= min(NEIGHBOR_DENSE_MAX_CELLS, NEIGHBOR_DENSE_CELLS_PER_POINT * n):
            cell = ((batch.long() * dx + g[:, 0]) * dy + g[:, 1]) * dz + g[:, 2]
            grid = torch.full((cells,), n, dtype=torch.int32, device=g.device)
            grid[cell] = torch.arange(n, dtype=torch.int32, device=g.device)
            d = _neighbor_deltas(g.device)
            return grid[cell[:, None] + ((d[:, 0] * dy + d[:, 1]) * dz + d[:, 2])].long()
    keys = _voxel_keys(grid_coord, batch)
    sorted_keys, perm = torch.sort(keys)
    deltas = _neighbor_deltas(grid_coord.device)
    delta_keys = (deltas[:, 0] << 34) + (deltas[:, 1] << 17) + deltas[:, 2]  # (27,)
    queries = keys[:, None] + delta_keys[None, :]  # (N, 27)
    pos = torch.searchsorted(sorted_keys, queries).clamp_(max=n - 1)
    found = sorted_keys[pos] == queries
    return torch.where(found, perm[pos], torch.full_like(pos, n))


#: A layout trims its tail patches' queries (:class:`QueryTrim`) when that saves at least this share
#: of the attention's query rows ...
QUERY_TRIM_MIN_SAVING = 0.05
#: ... and at least this many (query, key) pairs per head: below it the second attention call, the
#: query slice and the packed output cost more than they save (measured on CPU, f+b: windows of 128
#: with 16 tails saving 59k pairs ran 7% slower trimmed, one 512-window tail saving 211k pairs 25%
#: faster, a 1024-window tail saving 977k pairs 1.5x).
QUERY_TRIM_MIN_PAIRS = 1 << 17


@dataclass(eq=False)
class QueryTrim:
    """A layout's patches with the queries the overlap of tail patches does not need left out.

    A sample with n > K points whose n is not a multiple of K ends in a tail patch (its last K
    curve positions) that writes only its last ``r = n mod K`` slots: the other queries' outputs
    are computed and thrown away. Here the patches are reordered, full patches first (in the
    layout's order) and tail patches last (in sample order, so each sample's patches keep their
    relative order); an attention runs the full patches as before and the tail patches with
    their last ``query_width`` slots as queries (all slots as keys). Each query row depends only on
    its own query and the keys, so every point's output is the untrimmed one, bit for bit.

    Attributes:
        index: (P, W) int64 the layout's ``index`` in this order.
        valid: (P, W) bool the layout's ``valid`` in this order (tail patches are never padded).
        patch_batch: (P,) int64 sample of each patch in this order.
        num_full: P_f, patches ``[0, P_f)`` keep every query; ``[P_f, P)`` are the tail patches.
        query_width: R, the tail patches' queries are their slots ``[W - R, W)`` (R = max r).
        point_patch / point_pos: (N,) int64 patch (in this order) and slot that write each point.
    """

    index: Tensor
    valid: Tensor
    patch_batch: Tensor
    num_full: int
    query_width: int
    point_patch: Tensor
    point_pos: Tensor

    def output_rows(self, width: int, extra: int = 0) -> Tensor:
        """(N,) row of each point's output in the packed attention output
        ``[full patches (P_f·(W+extra)); tail patches ((P - P_f)·(R+extra))]``, where each patch's
        rows are its query slots followed by ``extra`` appended tokens (the action tokens)."""
        length, tail_length = width + extra, self.query_width + extra
        tail = self.point_patch >= self.num_full
        tail_row = (self.num_full * length + (self.point_patch - self.num_full) * tail_length
                    + self.point_pos - (width - self.query_width))
        return torch.where(tail, tail_row, self.point_patch * length + self.point_pos)


@dataclass(eq=False)
class PatchLayout:
    """Serialized attention windows of one stage and one curve order (the flash patch rule).

    Per sample with n points and window size K: n <= K gives one patch of n points; otherwise
    patches are consecutive chunks of K curve positions, the last patch being the last K positions;
    points covered twice keep the output of their earlier patch. Width ``W = min(K, max n)``.

    Attributes:
        index: (P, W) int64 point rows of each slot (in curve order); padding slots repeat a valid row.
        valid: (P, W) bool, False for padding slots (only in patches of samples with n < W).
        write: (P, W) bool, True where this slot's output is the point's output.
        patch_batch: (P,) int64 sample of each patch.
        patches_per_sample: (B,) int64 number of patches of each sample.
        point_slot: (N,) int64 flat slot ``p * W + w`` that writes point i's output.
        has_padding: whether any slot is invalid (an attention mask is needed).
        query_trim: the same patches with the tail patches' unneeded queries left out
            (:class:`QueryTrim`), or None where that saves less than :data:`QUERY_TRIM_MIN_SAVING`
            of the query rows or :data:`QUERY_TRIM_MIN_PAIRS` (query, key) pairs.
    """

    index: Tensor
    valid: Tensor
    write: Tensor
    patch_batch: Tensor
    patches_per_sample: Tensor
    point_slot: Tensor
    has_padding: bool
    query_trim: QueryTrim | None = None

    @property
    def num_patches(self) -> int:
        return self.index.shape[0]

    @property
    def width(self) -> int:
        return self.index.shape[1]

    def gather(self, x: Tensor) -> Tensor:
        """Per-point ``x (N, D)`` -> per-slot ``(P, W, D)``."""
        return x[self.index]

    def scatter(self, y: Tensor) -> Tensor:
        """Per-slot ``y (P, W, D)`` -> per-point ``(N, D)`` taking each point's writing slot."""
        return y.reshape(-1, y.shape[-1])[self.point_slot]

    def attn_mask(self) -> Tensor | None:
        """Key mask for ``F.scaled_dot_product_attention``: (P, 1, 1, W) bool (True = attend), or None."""
        return self.valid[:, None, None, :] if self.has_padding else None

    def mean_over_patches(self, y: Tensor, trimmed: bool = False) -> Tensor:
        """Average per-patch ``y (P, ...)`` over each sample's patches -> ``(B, ...)``;
        ``trimmed``: ``y``'s patches are in :attr:`query_trim`'s order (same sums, same order per sample)."""
        num_samples = self.patches_per_sample.shape[0]
        patch_batch = self.query_trim.patch_batch if trimmed else self.patch_batch
        out = y.new_zeros((num_samples, *y.shape[1:]))
        out = out.index_add(0, patch_batch, y)
        return out / self.patches_per_sample.to(y.dtype).view(-1, *([1] * (y.dim() - 1)))


def patch_partition(point: Point, order_index: int, patch_size: int) -> PatchLayout:
    """Build the :class:`PatchLayout` of ``point`` for curve ``order_index`` and window ``patch_size``.

    Vectorised (no loop over samples or patches); one host sync for the layout size. Use
    :meth:`Point.patch_layout` to get a cached one.
    """
    if point.serialized_order is None:
        raise ValueError("point is not serialized; call Point.serialize(...) before building patches")
    if patch_size < 1:
        raise ValueError(f"patch_size must be >= 1, got {patch_size}")
    order = point.serialized_order[order_index]  # (N,) rows in curve order
    offset = point.offset
    device = offset.device
    starts = torch.cat([offset.new_zeros(1), offset[:-1]])
    counts = offset - starts
    k = patch_size
    n_patches = torch.where(counts > k, (counts + k - 1) // k, torch.ones_like(counts))
    tail_writes = counts - (n_patches - 1) * k  # r: slots the last patch writes
    overlaps = (counts > k) & (tail_writes < k)  # samples whose last patch is a tail with an overlap
    sizes = torch.stack([n_patches.sum(), counts.max(), counts.min(), overlaps.sum(),
                         torch.where(overlaps, tail_writes, 0).max()]).tolist()
    num_patches, width, min_count = int(sizes[0]), min(k, int(sizes[1])), int(sizes[2])
    num_tails, query_width = int(sizes[3]), int(sizes[4])
    patch_batch = torch.repeat_interleave(
        torch.arange(offset.shape[0], device=device), n_patches, output_size=num_patches
    )
    first_patch = torch.cumsum(n_patches, 0) - n_patches
    j = torch.arange(num_patches, device=device) - first_patch[patch_batch]  # patch index in sample
    n = counts[patch_batch]
    is_tail = (j == n_patches[patch_batch] - 1) & (n > k)
    start = torch.where(is_tail, n - k, j * k)  # first curve position of the patch
    pos = start[:, None] + torch.arange(width, device=device)[None, :]  # (P, W)
    valid = pos < n[:, None]
    write = valid & (pos >= (j * k)[:, None])
    pos = torch.minimum(pos, (n - 1)[:, None])
    index = order[starts[patch_batch][:, None] + pos]
    slots = torch.arange(num_patches * width, device=device).view(num_patches, width)
    point_slot = torch.empty(order.shape[0], dtype=torch.long, device=device)
    point_slot[index[write]] = slots[write]
    trim = None
    saved_rows = num_tails * (width - query_width)
    if (num_tails and saved_rows >= QUERY_TRIM_MIN_SAVING * num_patches * width
            and saved_rows * width >= QUERY_TRIM_MIN_PAIRS):
        is_overlap_tail = is_tail & overlaps[patch_batch]
        order_trim = torch.argsort(is_overlap_tail.to(torch.int8), stable=True)  # full patches, then tails
        rank = torch.empty_like(order_trim)
        rank[order_trim] = torch.arange(num_patches, device=device)
        trim = QueryTrim(index=index[order_trim], valid=valid[order_trim], patch_batch=patch_batch[order_trim],
                         num_full=num_patches - num_tails, query_width=query_width,
                         point_patch=rank[point_slot // width], point_pos=point_slot % width)
    return PatchLayout(
        index=index,
        valid=valid,
        write=write,
        patch_batch=patch_batch,
        patches_per_sample=n_patches,
        point_slot=point_slot,
        has_padding=min_count < width,
        query_trim=trim,
    )


@dataclass(eq=False)
class Point:
    """A packed batch of point clouds flowing through the network.

    Attributes:
        coord: (N, 3) float, metres (stage s >= 1: mean of the pooled points).
        feat: (N, C) float features.
        offset: (B,) int64 cumulative point counts.
        batch: (N,) int64 sample index of each row (non-decreasing).
        grid_coord: (N, 3) int64 voxel coordinates (>= 0), one point per voxel per sample.
        grid_size: voxel edge of ``grid_coord`` in metres.
        serialized_code / serialized_order / serialized_inverse: (n_orders, N) int64 curve codes,
            ``argsort`` of the codes (rows in curve order) and its inverse; None before serialization.
        serialized_depth: (B,) int64 curve depth per sample.
        pooling_parent: the finer point this one was pooled from (None at stage 0).
        pooling_inverse: (N_parent,) int64 row of this point that each parent row was pooled into.
        mask: optional (N,) bool, rows replaced by the embedding's mask token.
        cache: geometry tables (neighbour table, patch layouts) shared with :meth:`with_feat` copies.
    """

    coord: Tensor
    feat: Tensor
    offset: Tensor
    batch: Tensor
    grid_coord: Tensor
    grid_size: float
    serialized_code: Tensor | None = None
    serialized_order: Tensor | None = None
    serialized_inverse: Tensor | None = None
    serialized_depth: Tensor | None = None
    pooling_parent: Point | None = None
    pooling_inverse: Tensor | None = None
    mask: Tensor | None = None
    cache: dict[Any, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def from_batch(
        cls,
        coord: Tensor,
        feat: Tensor,
        offset: Tensor,
        grid_size: float,
        grid_coord: Tensor | None = None,
        validate: bool = True,
    ) -> Point:
        """Build a point batch from packed arrays (see the module docstring).

        ``grid_coord`` defaults to :func:`compute_grid_coord` (``floor(coord / grid_size) -
        per-sample min``). With ``validate`` the inputs are checked (:meth:`validate`).
        """
        if not isinstance(grid_size, float | int) or not grid_size > 0:
            raise ValueError(f"grid_size must be a positive number of metres, got {grid_size!r}")
        if not isinstance(offset, Tensor) or offset.dim() != 1 or offset.dtype != torch.long:
            raise ValueError(
                f"offset must be a 1-D int64 tensor of cumulative counts, got "
                f"{getattr(offset, 'dtype', type(offset))} {tuple(getattr(offset, 'shape', ()))}"
            )
        if validate:
            _check_coord_feat(coord, feat, offset)
        batch = offset_to_batch(offset, coord.shape[0])
        if grid_coord is None:
            grid_coord = compute_grid_coord(coord, batch, offset.shape[0], float(grid_size))
        point = cls(coord=coord, feat=feat, offset=offset, batch=batch, grid_coord=grid_coord.long(),
                    grid_size=float(grid_size))
        if validate:
            point.validate()
        return point

    @property
    def num_samples(self) -> int:
        return self.offset.shape[0]

    @property
    def num_points(self) -> int:
        return self.coord.shape[0]

    def with_feat(self, feat: Tensor) -> Point:
        """A copy with new features; geometry, serialization and caches are shared."""
        return dataclasses.replace(self, feat=feat)

    def validate(self) -> None:
        """Raise ValueError with a fix hint if the batch is malformed (host syncs; not for hot loops)."""
        _check_coord_feat(self.coord, self.feat, self.offset)
        n = self.coord.shape[0]
        if self.grid_coord.shape != (n, 3):
            raise ValueError(f"grid_coord must be (N, 3) = ({n}, 3), got {tuple(self.grid_coord.shape)}")
        if self.batch.shape != (n,):
            raise ValueError(f"batch must be (N,) = ({n},), got {tuple(self.batch.shape)}")
        if bool((self.grid_coord < 0).any()):
            raise ValueError("grid_coord must be >= 0; subtract the per-sample minimum (compute_grid_coord)")
        gmax = int(self.grid_coord.max())
        if gmax + 1 >= 1 << MAX_DEPTH:
            raise ValueError(
                f"grid coordinates up to {gmax} exceed the serialization depth ({MAX_DEPTH} bits, "
                f"< {1 << MAX_DEPTH} voxels per axis) at grid_size={self.grid_size}; increase grid_size "
                "or crop the cloud to the workspace"
            )
        if self.num_samples >= 1 << 12:
            raise ValueError(f"at most {(1 << 12) - 1} samples per batch, got {self.num_samples}; split it")
        keys = torch.sort(_voxel_keys(self.grid_coord, self.batch)).values
        if bool((keys[1:] == keys[:-1]).any()):
            raise ValueError(
                f"two points of one sample share a voxel of grid_size={self.grid_size}; keep one point "
                "per voxel first (pointact.ptv3.grid_sample, or voxelize at the encoder's grid_size)"
            )

    def serialize(
        self, orders: tuple[str, ...], depth_mode: str = "per_sample", shuffle: bool = False
    ) -> Point:
        """A copy with serialization codes for ``orders`` (rows permuted at random if ``shuffle``)."""
        from .serialization import serialize

        code, order, inverse, depth = serialize(
            self.grid_coord, self.batch, self.num_samples, orders, depth_mode  # type: ignore[arg-type]
        )
        if shuffle:
            perm = torch.randperm(code.shape[0]).to(code.device)
            code, order, inverse = code[perm], order[perm], inverse[perm]
        return dataclasses.replace(
            self, serialized_code=code, serialized_order=order, serialized_inverse=inverse,
            serialized_depth=depth, cache={},
        )

    def neighbors(self) -> Tensor:
        """Cached (N, 27) :func:`neighbor_table` of this stage."""
        table = self.cache.get("neighbors")
        if table is None:
            table = neighbor_table(self.grid_coord, self.batch)
            self.cache["neighbors"] = table
        return table

    def patch_layout(self, order_index: int, patch_size: int) -> PatchLayout:
        """Cached :func:`patch_partition` for (order_index, patch_size)."""
        key = ("patch", order_index, patch_size)
        layout = self.cache.get(key)
        if layout is None:
            layout = patch_partition(self, order_index, patch_size)
            self.cache[key] = layout
        return layout


def _check_coord_feat(coord: Tensor, feat: Tensor, offset: Tensor) -> None:
    if not isinstance(coord, Tensor) or coord.dim() != 2 or coord.shape[1] != 3:
        raise ValueError(f"coord must be an (N, 3) tensor, got {tuple(getattr(coord, 'shape', ()))}")
    if not coord.is_floating_point():
        raise ValueError(f"coord must be floating point (metres), got {coord.dtype}")
    n = coord.shape[0]
    if n == 0:
        raise ValueError("empty point cloud: coord has 0 rows; every sample needs at least one point")
    if not isinstance(feat, Tensor) or feat.dim() != 2:
        raise ValueError(f"feat must be an (N, C) tensor, got {tuple(getattr(feat, 'shape', ()))}")
    if not feat.is_floating_point():
        raise ValueError(f"feat must be floating point, got {feat.dtype}; convert with feat.float()")
    if feat.shape[0] != n:
        raise ValueError(
            f"coord has {n} rows but feat has {feat.shape[0]}; pass one feature row per point"
        )
    if not bool(torch.isfinite(coord).all()):
        bad = int((~torch.isfinite(coord)).any(dim=1).sum())
        raise ValueError(f"coord has {bad} rows with NaN/inf; drop invalid points (e.g. zero depth) first")
    if not bool(torch.isfinite(feat).all()):
        raise ValueError("feat contains NaN/inf; clean the features before the encoder")
    if offset.dim() != 1 or offset.numel() == 0:
        raise ValueError("offset must be a non-empty (B,) int64 tensor of cumulative counts")
    counts = torch.diff(offset, prepend=offset.new_zeros(1))
    if bool((counts <= 0).any()):
        raise ValueError(
            f"offset must be strictly increasing and positive (no empty samples), got {offset.tolist()}"
        )
    if int(offset[-1]) != n:
        raise ValueError(f"offset[-1] = {int(offset[-1])} must equal the number of points {n}")
