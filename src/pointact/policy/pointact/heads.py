"""Action heads: chunk regression and point-anchored keypoint classification.

Both heads read the final action tokens of an action expert. The classification head also reads
the final per-point features (packed ``(N_total, C)`` + ``offset (B,)``).

Point-anchored classification (docs/architecture.md, "Heads"): every point ``p`` of a sample, with feature ``f_p``
concatenated with the chunk-step token ``t_h``, predicts per axis ``a`` logits over ``pos_bins``
candidate positions ``p_a + (b - pos_bins/2)·bin_size_m``. Per sample, chunk step and axis one
softmax runs over all (point, bin) pairs of that sample (a packed segment softmax). The target puts
mass on every candidate within one bin of the ground truth (triangular weights, nearest candidate
as fallback when none is that close), so the label's argmax is the nearest candidate. Decoding
takes one anchor point per sample and step (its best bins score highest summed over the three
axes) and that point's best bin per axis: encode → decode is exact to ``bin_size_m / 2``.
Rotations are Euler 'xyz' angles in ``rot_bins`` bins over ``[-π, π)`` with wrap-around; the
gripper is a BCE logit.

Action layout of the classification head: ``[x, y, z (m, world), rx, ry, rz (rad, Euler 'xyz'),
gripper_open (0/1)]``, i.e. ``action_dim == 7``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from pointact.policy.layers import masked_mean

__all__ = [
    "PointClassificationHead",
    "RegressionHead",
    "decode_euler_bins",
    "decode_position_logits",
    "encode_euler_bins",
    "encode_position_labels",
    "segment_log_softmax",
    "segment_reduce",
    "segment_soft_label_kl",
    "sparse_position_labels",
]


def segment_reduce(src: torch.Tensor, batch: torch.Tensor, n_segments: int, reduce: str) -> torch.Tensor:
    """Reduce rows of ``src (N, *S)`` by segment ``batch (N,)`` -> ``(n_segments, *S)``.

    ``reduce`` is ``"sum"``, ``"amax"`` or ``"amin"``; empty segments give 0 / -inf / +inf.
    """
    if src.dtype.is_floating_point:
        fill = {"sum": 0.0, "amax": -torch.inf, "amin": torch.inf}[reduce]
    else:
        info = torch.iinfo(src.dtype)
        fill = {"sum": 0, "amax": info.min, "amin": info.max}[reduce]
    out = src.new_full((n_segments, *src.shape[1:]), fill)
    index = batch.view(-1, *([1] * (src.dim() - 1))).expand_as(src)
    if reduce == "sum":
        return out.scatter_add(0, index, src)
    return out.scatter_reduce(0, index, src, reduce, include_self=True)


def _mlp(d_in: int, d_hidden: int, d_out: int, n_layers: int, dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = d_in
    for _ in range(max(n_layers - 1, 0)):
        layers += [nn.Linear(d, d_hidden), nn.GELU(), nn.Dropout(dropout)]
        d = d_hidden
    layers.append(nn.Linear(d, d_out))
    return nn.Sequential(*layers)


class RegressionHead(nn.Module):
    """MLP on the H chunk tokens ``(B, H, D)`` -> normalised actions ``(B, H, action_dim)``."""

    def __init__(self, d_model: int, action_dim: int, hidden: int, n_layers: int = 2, dropout: float = 0.0):
        super().__init__()
        self.norm = nn.LayerNorm(d_model)
        self.mlp = _mlp(d_model, hidden, action_dim, n_layers, dropout)

    def forward(self, chunk_tokens: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.norm(chunk_tokens))

    @staticmethod
    def loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, kind: str = "l2") -> torch.Tensor:
        """Mean L2 (squared) or L1 error over the valid chunk steps ``valid (B, H)`` and action dims."""
        err = (pred - target).square() if kind == "l2" else (pred - target).abs()
        return masked_mean(err, valid)


# ----------------------------------------------------------------------------- segment softmax


def segment_log_softmax(logits: torch.Tensor, batch: torch.Tensor, n_segments: int) -> torch.Tensor:
    """Log-softmax of ``logits (N, *S, nb)`` over all (row, bin) pairs sharing a segment.

    ``batch (N,)`` assigns rows to segments ``0..n_segments-1``; the softmax is taken
    independently for every index of the middle dims ``S``. Returns the same shape.
    """
    flat = logits.reshape(logits.shape[0], -1, logits.shape[-1])  # (N, S, nb)
    row_max = flat.detach().amax(-1)  # (N, S)
    seg_max = segment_reduce(row_max, batch, n_segments, "amax")  # (n_seg, S)
    shifted = flat - seg_max[batch].unsqueeze(-1)
    row_sum = shifted.exp().sum(-1)  # (N, S)
    seg_sum = segment_reduce(row_sum, batch, n_segments, "sum")
    lse = seg_sum.log() + seg_max  # (n_seg, S)
    return (flat - lse[batch].unsqueeze(-1)).reshape(logits.shape)


def _candidate_positions(coord: torch.Tensor, pos_bins: int, bin_size_m: float) -> torch.Tensor:
    """Candidate coordinates ``(N, 3, nb)``: ``coord[:, a] + (b - nb/2)·bin_size``."""
    offs = (torch.arange(pos_bins, device=coord.device, dtype=coord.dtype) - pos_bins // 2) * bin_size_m
    return coord.unsqueeze(-1) + offs  # (N, 3, nb)


_WINDOW = 4  # candidate bins per (point, step, axis) that can lie within one bin of a target


def _label_window(
    coord: torch.Tensor, batch: torch.Tensor, target_xyz: torch.Tensor, pos_bins: int, bin_size_m: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The only candidates a soft label can weight: ``(idx, w)``, both ``(N, H, 3, 4)``.

    Candidates within one bin of the target lie around the target's fractional bin index
    ``r = (target - p) / bin + nb/2``: bins ``floor(r) - 1 .. floor(r) + 2`` hold them all (with slack
    for rounding). ``w`` is the triangular weight ``max(0, 1 - |candidate - target| / bin)``,
    computed with the same float operations as over all ``nb`` candidates; bins outside
    ``[0, nb)`` get weight 0 (their ``idx`` is clamped into range).
    """
    t = target_xyz[batch]  # (N, H, 3)
    offs = (torch.arange(pos_bins, device=coord.device, dtype=coord.dtype) - pos_bins // 2) * bin_size_m
    r = (t - coord.unsqueeze(1)) / bin_size_m + pos_bins // 2
    raw = torch.floor(r).long().unsqueeze(-1) - 1 + torch.arange(_WINDOW, device=coord.device)
    inside = (raw >= 0) & (raw < pos_bins)
    idx = raw.clamp(0, pos_bins - 1)
    cand = coord[:, None, :, None] + offs[idx]  # = _candidate_positions(...)[:, None] at idx
    dist = (cand - t.unsqueeze(-1)).abs()
    w = torch.where(inside, (1.0 - dist / bin_size_m).clamp_min(0.0), torch.zeros_like(dist))
    return idx, w


def _dense_position_labels(
    coord: torch.Tensor, batch: torch.Tensor, target_xyz: torch.Tensor, pos_bins: int, bin_size_m: float
) -> torch.Tensor:
    """:func:`encode_position_labels` over all candidates, the nearest-candidate fallback included."""
    n_seg = target_xyz.shape[0]
    cand = _candidate_positions(coord, pos_bins, bin_size_m)  # (N, 3, nb)
    dist = (cand.unsqueeze(1) - target_xyz[batch].unsqueeze(-1)).abs()  # (N, H, 3, nb)
    w = (1.0 - dist / bin_size_m).clamp_min(0.0)
    seg_w = segment_reduce(w.sum(-1), batch, n_seg, "sum")  # (B, H, 3)
    # Nearest-candidate fallback (also breaks no ties where weights exist).
    row_min, row_arg = dist.min(-1)  # (N, H, 3)
    seg_min = segment_reduce(row_min, batch, n_seg, "amin")
    is_nearest = row_min == seg_min[batch]  # (N, H, 3); ties possible: share the mass
    near = F.one_hot(row_arg, pos_bins).to(w.dtype) * is_nearest.unsqueeze(-1).to(w.dtype)
    use_fallback = (seg_w <= 0)[batch].unsqueeze(-1)  # (N, H, 3, 1)
    w = torch.where(use_fallback, near, w)
    total = segment_reduce(w.sum(-1), batch, n_seg, "sum")
    return w / total[batch].unsqueeze(-1).clamp_min(1e-12)


def sparse_position_labels(
    coord: torch.Tensor, batch: torch.Tensor, target_xyz: torch.Tensor, pos_bins: int, bin_size_m: float
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The soft labels of :func:`encode_position_labels` as ``(idx, value)``, both ``(N, H, 3, 4)``:
    the dense labels are 0 except ``labels[..., idx] = value`` (summed over repeated ``idx``).

    ``None`` when some (sample, step, axis) has no candidate within one bin of its target (the
    target is over ``nb/2`` bins from every point along that axis): the nearest-candidate fallback
    of the dense labels is not windowed. One host sync.
    """
    n_seg = target_xyz.shape[0]
    idx, w = _label_window(coord, batch, target_xyz, pos_bins, bin_size_m)
    total = segment_reduce(w.sum(-1), batch, n_seg, "sum")  # (B, H, 3)
    if bool((total <= 0).any()):
        return None
    return idx, w / total[batch].unsqueeze(-1)


def encode_position_labels(
    coord: torch.Tensor,
    batch: torch.Tensor,
    target_xyz: torch.Tensor,
    pos_bins: int,
    bin_size_m: float,
) -> torch.Tensor:
    """Soft per-axis labels ``(N, H, 3, nb)`` for targets ``target_xyz (B, H, 3)`` (metres).

    Within every (sample, step, axis) the labels sum to 1 over that sample's (point, bin) pairs.
    Weights are ``max(0, 1 - |candidate - target| / bin_size)``; a (sample, step, axis) with no
    candidate that close puts all mass on its nearest candidate.
    """
    labels = _position_labels(coord, batch, target_xyz, pos_bins, bin_size_m)
    if not isinstance(labels, tuple):
        return labels
    idx, value = labels
    return value.new_zeros(*idx.shape[:-1], pos_bins).scatter_add_(-1, idx, value)


def _position_labels(
    coord: torch.Tensor, batch: torch.Tensor, target_xyz: torch.Tensor, pos_bins: int, bin_size_m: float
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """The soft labels sparse (:func:`sparse_position_labels`) where they can be, else dense (the
    nearest-candidate fallback): the form :func:`segment_soft_label_kl` takes."""
    sparse = sparse_position_labels(coord, batch, target_xyz, pos_bins, bin_size_m)
    return _dense_position_labels(coord, batch, target_xyz, pos_bins, bin_size_m) if sparse is None else sparse


class _SegmentSoftLabelKL(torch.autograd.Function):
    """``KL(labels || segment softmax(logits))`` per (segment, step, axis) with sparse labels.

    The value and gradient of ``segment_reduce((xlogy(l, l) - l * segment_log_softmax(z)).sum(-1))``
    for the dense labels ``l`` of ``(idx, value)``, in a few passes over the ``(N, S, nb)`` logits
    instead of autograd's ~20: ``d KL / d z = softmax(z) * sum(l) - l`` per segment.
    """

    @staticmethod
    def forward(ctx, logits, batch, n_seg, idx, value):
        # shapes: logits (N, S, nb) float32, batch (N,), idx / value (N, S, K) -> (n_seg, S)
        seg_max = segment_reduce(logits.detach().amax(-1), batch, n_seg, "amax")  # (n_seg, S)
        e = (logits - seg_max[batch].unsqueeze(-1)).exp_()  # (N, S, nb)
        seg_sum = segment_reduce(e.sum(-1), batch, n_seg, "sum")
        lse = seg_sum.log() + seg_max
        label_sum = segment_reduce(value.sum(-1), batch, n_seg, "sum")
        label_logit = segment_reduce((value * logits.gather(-1, idx)).sum(-1), batch, n_seg, "sum")
        entropy = segment_reduce(torch.xlogy(value, value).sum(-1), batch, n_seg, "sum")
        ctx.save_for_backward(e, seg_sum, label_sum, batch, idx, value)
        return entropy - label_logit + label_sum * lse

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        e, seg_sum, label_sum, batch, idx, value = ctx.saved_tensors
        scale = (grad * label_sum / seg_sum)[batch].unsqueeze(-1)  # (N, S, 1)
        grad_logits = e * scale  # softmax * sum(l) * g (not in place: backward may run twice)
        grad_logits.scatter_add_(-1, idx, -value * grad[batch].unsqueeze(-1))
        return grad_logits, None, None, None, None


def segment_soft_label_kl(
    logits: torch.Tensor, batch: torch.Tensor, n_segments: int, labels: torch.Tensor | tuple[torch.Tensor, torch.Tensor]
) -> torch.Tensor:
    """``KL(labels || softmax)`` per (segment, *S) of ``logits (N, *S, nb)`` -> ``(n_segments, *S)``.

    ``labels``: dense ``(N, *S, nb)`` or sparse ``(idx, value)`` (:func:`sparse_position_labels`);
    the softmax runs over each segment's (row, bin) pairs as in :func:`segment_log_softmax`.
    """
    if isinstance(labels, tuple):
        idx, value = labels
        flat = logits.reshape(logits.shape[0], -1, logits.shape[-1])
        kl = _SegmentSoftLabelKL.apply(flat, batch, n_segments, idx.reshape(*flat.shape[:2], -1),
                                       value.reshape(*flat.shape[:2], -1))
        return kl.reshape(n_segments, *logits.shape[1:-1])
    logp = segment_log_softmax(logits, batch, n_segments)
    # KL = cross-entropy - label entropy: the same gradients as the cross-entropy, 0 at the optimum
    kl_rows = (torch.xlogy(labels, labels) - labels * logp).sum(-1)
    return segment_reduce(kl_rows, batch, n_segments, "sum")


def _anchor_rows(logits: torch.Tensor, batch: torch.Tensor, n_segments: int) -> torch.Tensor:
    """Per sample and step the row (point) whose best bins score highest summed over the three axes,
    ``(B, H)`` int64 (the first in packed order on ties); ``logits (N, H, 3, nb)``."""
    score = logits.float().amax(-1).sum(-1)  # (N, H)
    seg_best = segment_reduce(score, batch, n_segments, "amax")
    n = score.shape[0]
    row_id = torch.arange(n, device=score.device).view(n, 1).expand_as(score)
    key = torch.where(score == seg_best[batch], row_id, torch.full_like(row_id, n))
    return segment_reduce(key, batch, n_segments, "amin").clamp_max(n - 1).long()


def decode_position_logits(
    logits: torch.Tensor,
    coord: torch.Tensor,
    batch: torch.Tensor,
    n_segments: int,
    pos_bins: int,
    bin_size_m: float,
) -> torch.Tensor:
    """Absolute positions ``(B, H, 3)``: per sample and step one anchor point (the highest best-bin
    logits summed over the axes) and, per axis, that point's best bin.

    ``logits (N, H, 3, nb)`` (or labels of that shape); ``coord (N, 3)`` metres. One point for all
    three axes: a per-axis argmax over all (point, bin) pairs can take x from one point and y from
    another, and on the keyframe demo those mixed targets (a grasp 2-9 cm beside the puck) were
    most of its failures (docs/results.md, "One anchor for all three axes").
    """
    rows = _anchor_rows(logits, batch, n_segments)  # (B, H)
    steps = torch.arange(rows.shape[1], device=rows.device).expand_as(rows)
    best_bin = logits[rows, steps].argmax(-1)  # (B, H, 3)
    return coord[rows] + (best_bin - pos_bins // 2).to(coord.dtype) * bin_size_m


def encode_euler_bins(angle_rad: torch.Tensor, rot_bins: int) -> torch.Tensor:
    """Bin index (int64, same shape) of angles; bins cover ``[-π, π)`` with wrap-around."""
    res = 2 * math.pi / rot_bins
    return torch.floor((angle_rad + math.pi) / res).long().remainder(rot_bins)


def decode_euler_bins(index: torch.Tensor, rot_bins: int) -> torch.Tensor:
    """Bin centre (radians, in ``[-π, π)``) of bin indices."""
    res = 2 * math.pi / rot_bins
    return -math.pi + (index.to(torch.float32) + 0.5) * res


class PointClassificationHead(nn.Module):
    """Point-anchored keypoint head (see module docstring). Action layout ``[xyz, euler xyz, open]``."""

    def __init__(
        self,
        d_point: int,
        d_action: int,
        hidden: int,
        pos_bins: int,
        bin_size_m: float,
        rot_bins: int,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.pos_bins, self.bin_size_m, self.rot_bins = pos_bins, bin_size_m, rot_bins
        self.point_norm = nn.LayerNorm(d_point)
        self.token_norm = nn.LayerNorm(d_action)
        # First layer of the MLP on [f_p ; t_h], split so the (N, H, hidden) sum is formed once.
        self.in_point = nn.Linear(d_point, hidden)
        self.in_token = nn.Linear(d_action, hidden, bias=False)
        self.pos_out = nn.Sequential(nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, hidden), nn.GELU(),
                                     nn.Linear(hidden, 3 * pos_bins))
        self.rot_out = _mlp(d_action, hidden, 3 * rot_bins + 1, 2, dropout)

    def forward(
        self, point_feat: torch.Tensor, batch: torch.Tensor, chunk_tokens: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``point_feat (N, Dp)``, ``batch (N,)``, ``chunk_tokens (B, H, Da)`` ->
        position logits ``(N, H, 3, nb)``, rotation logits ``(B, H, 3, rot_bins)``, open logit ``(B, H)``."""
        t = self.token_norm(chunk_tokens)
        h = self.in_point(self.point_norm(point_feat)).unsqueeze(1) + self.in_token(t)[batch]  # (N, H, hidden)
        pos = self.pos_out(h).unflatten(-1, (3, self.pos_bins))
        rot_open = self.rot_out(t)
        rot = rot_open[..., :-1].unflatten(-1, (3, self.rot_bins))
        return pos, rot, rot_open[..., -1]

    def loss(
        self,
        outputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        coord: torch.Tensor,
        batch: torch.Tensor,
        action: torch.Tensor,
        valid: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Position KL (soft-label cross-entropy minus label entropy), rotation cross-entropy and
        gripper BCE, each averaged over the valid steps ``(B, H)``; returns (sum, terms)."""
        pos_logits, rot_logits, open_logit = outputs
        n_seg = action.shape[0]
        xyz = action[..., :3].to(coord.dtype)
        # KL(labels || softmax) = cross-entropy - label entropy: the same gradients as the
        # cross-entropy, but 0 at the optimum (the soft labels have entropy > 0). The labels are
        # sparse (<= 4 candidates per point and axis) unless a target is out of every point's range.
        labels = _position_labels(coord, batch, xyz, self.pos_bins, self.bin_size_m)
        kl = segment_soft_label_kl(pos_logits.float(), batch, n_seg, labels)  # (B, H, 3)
        pos_loss = masked_mean(kl, valid)
        rot_target = encode_euler_bins(action[..., 3:6], self.rot_bins)  # (B, H, 3)
        rot_ce = F.cross_entropy(rot_logits.float().flatten(0, -2), rot_target.flatten(), reduction="none")
        rot_loss = masked_mean(rot_ce.view(rot_target.shape), valid)
        open_bce = F.binary_cross_entropy_with_logits(open_logit.float(), (action[..., 6] > 0.5).float(),
                                                      reduction="none")
        open_loss = masked_mean(open_bce, valid)
        loss = pos_loss + rot_loss + open_loss
        return loss, {"pos_kl": pos_loss, "rot_ce": rot_loss, "open_bce": open_loss}

    def anchor_points(
        self, outputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor], coord: torch.Tensor, batch: torch.Tensor
    ) -> torch.Tensor:
        """The cloud point each prediction is anchored on, ``(B, H, 3)`` metres: per sample and step
        the point whose best bins score highest summed over the three axes (first in packed order
        on ties), the point :meth:`decode` offsets on every axis."""
        return coord[_anchor_rows(outputs[0], batch, outputs[1].shape[0])]

    def decode(
        self, outputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor], coord: torch.Tensor, batch: torch.Tensor
    ) -> torch.Tensor:
        """Actions ``(B, H, 7)`` in robot units from the head outputs."""
        pos_logits, rot_logits, open_logit = outputs
        n_seg = rot_logits.shape[0]
        xyz = decode_position_logits(pos_logits, coord, batch, n_seg, self.pos_bins, self.bin_size_m)
        rot = decode_euler_bins(rot_logits.argmax(-1), self.rot_bins)
        grip = (open_logit > 0).to(xyz.dtype).unsqueeze(-1)
        return torch.cat([xyz, rot.to(xyz.dtype), grip], dim=-1)
