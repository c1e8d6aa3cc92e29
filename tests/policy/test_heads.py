"""Point-anchored classification labels, segment softmax, Euler bins, regression loss masking."""

import math

import pytest
import torch

from pointact.policy.pointact.heads import (
    PointClassificationHead,
    RegressionHead,
    decode_euler_bins,
    decode_position_logits,
    encode_euler_bins,
    encode_position_labels,
    segment_log_softmax,
    segment_soft_label_kl,
    sparse_position_labels,
)
from pointact.policy.pointact.heads import _dense_position_labels as dense_position_labels
from pointact.ptv3 import offset_to_batch


def _cloud(counts, seed=0):
    g = torch.Generator().manual_seed(seed)
    offset = torch.cumsum(torch.tensor(counts), 0)
    coord = torch.rand(int(offset[-1]), 3, generator=g) * 0.5
    return coord, offset, offset_to_batch(offset)


@pytest.mark.parametrize("bin_size", [0.01, 0.02])
def test_label_round_trip_exact_to_half_bin(bin_size):
    coord, offset, batch = _cloud([40, 7, 90])
    g = torch.Generator().manual_seed(1)
    # targets inside the cloud's range, plus one far outside every point's bins (fallback)
    target = torch.rand(3, 2, 3, generator=g) * 0.5
    target[2, 1] = torch.tensor([5.0, -5.0, 0.25])
    labels = encode_position_labels(coord, batch, target, 100, bin_size)
    assert torch.all(labels >= 0)
    sums = torch.zeros(3, 2, 3).index_add(0, batch, labels.sum(-1))
    torch.testing.assert_close(sums, torch.ones(3, 2, 3))
    decoded = decode_position_logits(labels, coord, batch, 3, 100, bin_size)
    err = (decoded - target).abs()
    assert err[:2].max() <= bin_size / 2 + 1e-6
    assert err[2, 0].max() <= bin_size / 2 + 1e-6
    # outside the range: all mass on the nearest candidate, the extreme offset of the extreme point
    own = slice(int(offset[1]), None)
    x_row, y_row = int(coord[own, 0].argmax()) + int(offset[1]), int(coord[own, 1].argmin()) + int(offset[1])
    assert float(labels[x_row, 1, 0, 99]) == pytest.approx(1.0) and float(labels[y_row, 1, 1, 0]) == pytest.approx(1.0)


def test_labels_only_use_own_sample_points():
    coord, _offset, batch = _cloud([30, 30])
    coord[30:] += 10.0  # sample 1 lives far away
    target = torch.tensor([[[0.2, 0.2, 0.2]], [[10.2, 10.2, 10.2]]])
    labels = encode_position_labels(coord, batch, target, 20, 0.01)
    decoded = decode_position_logits(labels, coord, batch, 2, 20, 0.01)
    assert (decoded - target).abs().max() <= 0.005 + 1e-6


def test_segment_log_softmax_matches_per_sample_softmax():
    _coord, offset, batch = _cloud([5, 9, 3])
    logits = torch.randn(17, 2, 3, 8) * 5
    out = segment_log_softmax(logits, batch, 3)
    starts = [0, 5, 14]
    for b, (s, e) in enumerate(zip(starts, offset.tolist())):  # noqa: B007
        ref = logits[s:e].permute(1, 2, 0, 3).reshape(2, 3, -1).log_softmax(-1)
        torch.testing.assert_close(out[s:e].permute(1, 2, 0, 3).reshape(2, 3, -1), ref)
    assert b == 2


@pytest.mark.parametrize("bin_size", [0.01, 0.02])
def test_sparse_labels_equal_the_labels_over_all_candidates(bin_size):
    """The 4-candidate window holds every non-zero label: bit-identical to the dense computation,
    also for targets at the edge of the candidate range; a target out of every point's range (the
    nearest-candidate fallback) is left to the dense labels."""
    coord, offset, batch = _cloud([40, 7, 90, 33], seed=3)
    g = torch.Generator().manual_seed(4)
    target = torch.rand(4, 2, 3, generator=g) * 0.5
    target[3, 0] = coord[offset[2]] + torch.tensor([0.5 * 100 * bin_size - 1e-4, -0.5 * 100 * bin_size, 0.0])
    target[1, 1] = coord[offset[0] + 2] + 3 * bin_size  # exactly on a candidate
    dense = dense_position_labels(coord, batch, target, 100, bin_size)
    idx, value = sparse_position_labels(coord, batch, target, 100, bin_size)
    assert idx.shape == value.shape == (coord.shape[0], 2, 3, 4)
    rebuilt = torch.zeros_like(dense).scatter_add_(-1, idx, value)
    assert torch.equal(rebuilt, dense)
    assert torch.equal(encode_position_labels(coord, batch, target, 100, bin_size), dense)
    target[2, 1, 2] = 9.0
    assert sparse_position_labels(coord, batch, target, 100, bin_size) is None
    assert torch.equal(encode_position_labels(coord, batch, target, 100, bin_size),
                       dense_position_labels(coord, batch, target, 100, bin_size))


def test_fused_soft_label_kl_matches_autograd_through_the_segment_softmax():
    coord, offset, batch = _cloud([40, 7, 90])
    g = torch.Generator().manual_seed(5)
    target = coord[offset - 1].unsqueeze(1) + torch.randn(3, 2, 3, generator=g) * 0.02
    logits = (torch.randn(coord.shape[0], 2, 3, 100, generator=g) * 3).requires_grad_()
    weights = torch.rand(3, 2, 3, generator=g)
    dense = dense_position_labels(coord, batch, target, 100, 0.01)
    ref = segment_soft_label_kl(logits, batch, 3, dense)  # segment_log_softmax + xlogy through autograd
    (ref_grad,) = torch.autograd.grad((ref * weights).sum(), logits)
    kl = segment_soft_label_kl(logits, batch, 3, sparse_position_labels(coord, batch, target, 100, 0.01))
    (grad,) = torch.autograd.grad((kl * weights).sum(), logits)
    torch.testing.assert_close(kl, ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad, ref_grad, rtol=1e-5, atol=1e-7)
    assert (kl >= -1e-5).all()
    # float64 finite differences on a small case (the backward may also run twice)
    b2 = torch.tensor([0, 0, 0, 1, 1])
    c2 = torch.rand(5, 3, dtype=torch.float64, generator=g) * 0.05
    labels2 = sparse_position_labels(c2, b2, c2[[1, 3]].unsqueeze(1) + 0.004, 10, 0.01)
    z = torch.randn(5, 1, 3, 10, dtype=torch.float64, requires_grad=True, generator=g)
    w2 = torch.randn(2, 1, 3, dtype=torch.float64, generator=g)
    assert torch.autograd.gradcheck(lambda z: (segment_soft_label_kl(z, b2, 2, labels2) * w2).sum(), (z,))


def test_euler_bins_wrap_around():
    res = 2 * math.pi / 72
    a = torch.tensor([-math.pi, math.pi, math.pi - 1e-4, 3 * math.pi + 0.01, -0.5 * res, 0.0])
    idx = encode_euler_bins(a, 72)
    assert idx.tolist()[:2] == [0, 0]  # -π and π are the same angle
    assert idx[2] == 71
    assert idx[3] == encode_euler_bins(torch.tensor([-math.pi + 0.01]), 72)[0]
    assert idx[4] == 35 and idx[5] == 36
    # round trip: the bin centre is within half a bin of the angle, measured on the circle
    x = torch.linspace(-4 * math.pi, 4 * math.pi, 1001)
    d = decode_euler_bins(encode_euler_bins(x, 72), 72) - x
    wrapped = torch.remainder(d + math.pi, 2 * math.pi) - math.pi
    assert wrapped.abs().max() <= res / 2 + 1e-5


def test_classification_head_loss_and_decode_vectorised_over_batch():
    coord, _offset, batch = _cloud([20, 35])
    head = PointClassificationHead(6, 8, 16, pos_bins=20, bin_size_m=0.01, rot_bins=72)
    feat = torch.randn(55, 6)
    tokens = torch.randn(2, 1, 8)
    action = torch.cat([coord[[3, 40]].view(2, 1, 3), torch.zeros(2, 1, 3), torch.ones(2, 1, 1)], -1)
    out = head(feat, batch, tokens)
    loss, terms = head.loss(out, coord, batch, action, torch.ones(2, 1, dtype=torch.bool))
    assert set(terms) == {"pos_kl", "rot_ce", "open_bce"}
    loss.backward()
    # random init: cross entropy near log(#candidates) per axis
    assert float(terms["rot_ce"].detach()) == pytest.approx(math.log(72), rel=0.2)
    # batch-of-one results equal the batched ones
    single = head(feat[:20], batch[:20], tokens[:1])
    pred_b = head.decode(out, coord, batch)
    pred_1 = head.decode(single, coord[:20], batch[:20])
    torch.testing.assert_close(pred_b[:1], pred_1)


def test_regression_loss_ignores_padded_steps():
    pred = torch.zeros(2, 3, 2)
    target = torch.ones(2, 3, 2)
    target[1, 2] = 100.0
    pad = torch.tensor([[False, False, False], [False, False, True]])
    assert float(RegressionHead.loss(pred, target, ~pad, "l2")) == pytest.approx(1.0)
    assert float(RegressionHead.loss(pred, 2 * target, ~pad, "l1")) == pytest.approx(2.0)


def test_anchor_points_are_the_highest_scoring_point_of_each_sample():
    coord, _, batch = _cloud([30, 12])
    head = PointClassificationHead(8, 8, 16, pos_bins=10, bin_size_m=0.01, rot_bins=8)
    pos = torch.zeros(len(coord), 1, 3, 10)
    pos[5, 0, :, 3] = 4.0  # sample 0: point 5 wins on every axis
    pos[30 + 9, 0, 0, 1] = 2.0  # sample 1: point 9 wins on x only ...
    pos[30 + 4, 0, 1:, 7] = 1.5  # ... point 4 on y and z: summed over axes it scores higher
    out = (pos, torch.zeros(2, 1, 3, 8), torch.zeros(2, 1))
    anchors = head.anchor_points(out, coord, batch)
    assert anchors.shape == (2, 1, 3)
    torch.testing.assert_close(anchors[0, 0], coord[5])
    torch.testing.assert_close(anchors[1, 0], coord[30 + 4])
    # the decoded position is that anchor plus its best bin's offset, on every axis: sample 1's x
    # comes from point 4 too, not from point 9 where x alone scores highest (its best bin is 0)
    xyz = head.decode(out, coord, batch)[:, 0, :3]
    torch.testing.assert_close(xyz[0], coord[5] + (3 - 5) * 0.01)
    torch.testing.assert_close(xyz[1], coord[30 + 4] + torch.tensor([0 - 5, 7 - 5, 7 - 5]) * 0.01)
