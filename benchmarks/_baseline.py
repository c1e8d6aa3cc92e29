"""The baseline implementations (the code of commit 6a69752), kept for the before/after benchmarks only.

``with baseline():`` swaps them into :mod:`pointact.ptv3.sparse_conv` (the submanifold
convolution's CPU pair path: per-offset gathers, GEMMs and ``index_add_`` under autograd),
:mod:`pointact.ptv3.structure` (no query trim: tail windows attend with all their queries; neighbour
tables from sorted keys only), :mod:`pointact.ptv3.serialization` (the bit loops, no key tables) and
:mod:`pointact.policy.pointact.heads` (the classification head's dense soft labels and its position
KL through autograd, :func:`dense_head`) so one process can time "before" and "after" interleaved on
the same inputs. Not used by the library.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.weak import WeakTensorKeyDictionary

_CENTRE = 13
_PAIRS: WeakTensorKeyDictionary = WeakTensorKeyDictionary()


def _neighbor_pairs(neighbors: Tensor):
    cached = _PAIRS.get(neighbors)
    if cached is None:
        n = neighbors.shape[0]
        k_idx, i_idx = (neighbors < n).t().nonzero(as_tuple=True)
        j_idx = neighbors[i_idx, k_idx]
        counts = torch.bincount(k_idx, minlength=27).tolist()
        cached = (i_idx.split(counts), j_idx.split(counts), 2 * sum(counts) < 27 * n)
        _PAIRS[neighbors] = cached
    return cached


def _submconv3d_pairs(feat: Tensor, weight: Tensor, rows, cols) -> Tensor:
    w = weight.unbind(1)
    out = feat @ w[_CENTRE].t()
    for k in range(27):
        if k != _CENTRE and rows[k].numel() > 0:
            out.index_add_(0, rows[k], feat[cols[k]] @ w[k].t())
    return out


def submconv3d(feat: Tensor, weight: Tensor, neighbors: Tensor, bias: Tensor | None = None) -> Tensor:
    """``pointact.ptv3.sparse_conv.submconv3d`` as of commit 6a69752."""
    from pointact.ptv3.sparse_conv import _SubMConv3dFunction

    device_type = feat.device.type
    dtype = torch.get_autocast_dtype(device_type) if torch.is_autocast_enabled(device_type) else feat.dtype
    w = weight.reshape(weight.shape[0], 27, weight.shape[4]).to(dtype)
    with torch.autocast(device_type, enabled=False):
        use_pairs = device_type == "cpu" and dtype in (torch.float32, torch.float64)
        pairs = _neighbor_pairs(neighbors) if use_pairs else None
        if pairs is not None and pairs[2]:
            out = _submconv3d_pairs(feat.to(dtype), w, pairs[0], pairs[1])
        else:
            out = _SubMConv3dFunction.apply(feat.to(dtype), w, neighbors)
        if bias is not None:
            out = out + bias.to(dtype)
    return out


def _no_sparse_labels(*args, **kwargs) -> None:
    """``heads.sparse_position_labels`` in the baseline: none, so the loss takes the dense labels
    over all ``pos_bins`` candidates and the KL goes through ``segment_log_softmax`` under autograd."""
    return None


_HEAD_PATCHES = {"pointact.policy.pointact.heads": {"sparse_position_labels": _no_sparse_labels}}


def _no_table(grid_coord: Tensor, bits: int) -> bool:
    """``serialization._in_range`` patched to say no: z-order keys spread bit by bit, as in the baseline."""
    return False


# the baseline: the attention of every window with all its queries (no query trim), neighbour
# tables by sorted keys only, the curves' bit loops only
_PATCHES = {"pointact.ptv3.sparse_conv": {"submconv3d": submconv3d},
            "pointact.ptv3.structure": {"QUERY_TRIM_MIN_SAVING": float("inf"), "NEIGHBOR_DENSE_MAX_CELLS": 0},
            "pointact.ptv3.serialization": {"HILBERT_TABLE_MAX_DEPTH": -1, "_in_range": _no_table},
            **_HEAD_PATCHES}


def _patched(patches: dict) -> contextlib.AbstractContextManager:
    import importlib

    @contextlib.contextmanager
    def ctx() -> Iterator[None]:
        saved = []
        for module_name, attrs in patches.items():
            module = importlib.import_module(module_name)
            for name, value in attrs.items():
                saved.append((module, name, getattr(module, name)))
                setattr(module, name, value)
        try:
            yield
        finally:
            for module, name, value in reversed(saved):
                setattr(module, name, value)

    return ctx()


def baseline() -> contextlib.AbstractContextManager:
    """Run the step with all the baseline implementations patched in."""
    return _patched(_PATCHES)


def dense_head() -> contextlib.AbstractContextManager:
    """Only the classification head's baseline loss (dense labels, autograd KL) patched in."""
    return _patched(_HEAD_PATCHES)


__all__ = ["F", "baseline", "dense_head", "submconv3d"]
