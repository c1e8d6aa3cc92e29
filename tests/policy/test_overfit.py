"""The regression and classification policies overfit a small synthetic dataset."""

import pytest
import torch

from pointact.policy import ClassificationConfig, make_policy

from ._synth import make_batch
from .conftest import VARIANTS


def _train(policy, batch, lr, max_steps, factor):
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    first = None
    for _ in range(max_steps):
        loss, metrics = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first if first is not None else metrics["loss"]
        if metrics["loss"] < first / factor:
            break
    return first, metrics


def test_regression_overfits():
    cfg = VARIANTS["pointact_regression"]()
    policy = make_policy(cfg)
    batch = make_batch([40, 25, 60, 30], state_dim=3, action_dim=2, chunk=cfg.chunk_size, seed=3)
    first, last = _train(policy, batch, 2e-3, 120, 100)
    assert last["loss"] < first / 100, (first, last)
    policy.eval()
    err = (policy.predict_action_chunk(batch) - batch["action"]).abs()
    valid = ~batch["action_is_pad"]
    assert err[valid].max() < 0.35  # unit-variance targets fitted (the padded step is not trained)


def _keypoint_overfit(pos_bins, n_points, steps):
    cfg = VARIANTS["pointact_classification"](classification=ClassificationConfig(pos_bins=pos_bins, hidden=64))
    policy = make_policy(cfg)
    batch = make_batch([n_points] * 3, state_dim=3, chunk=1, keypoint=True, seed=3)
    first, last = _train(policy, batch, 3e-3, steps, 100)
    assert last["loss"] < first / 100, (first, last)
    policy.eval()
    pred = policy.predict_action_chunk(batch)
    target = batch["action"]
    assert (pred[..., :3] - target[..., :3]).abs().max() <= 0.01 + 1e-6  # within one bin
    assert (pred[..., 3:6] - target[..., 3:6]).abs().max() <= 2 * torch.pi / 72  # within one rotation bin
    torch.testing.assert_close(pred[..., 6], target[..., 6])


def test_classification_overfits_fast():
    _keypoint_overfit(pos_bins=20, n_points=20, steps=200)


@pytest.mark.slow
def test_classification_overfits_full_bins():
    _keypoint_overfit(pos_bins=100, n_points=40, steps=600)
