"""``Normalizer`` and ``compute_norm_stats`` against numpy references, every mode and edge case, and a policy
that overfits with non-identity statistics and predicts in robot units."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointact.policy import make_policy
from pointact.policy.normalize import Normalizer, NormStats, compute_norm_stats

from ._synth import make_batch
from .conftest import VARIANTS


def _stats(mean, std, q01, q99) -> NormStats:
    return NormStats(*(np.asarray(v, np.float32) for v in (mean, std, q01, q99)))


STATS = _stats(mean=[2.0, -1.0, 0.5], std=[4.0, 0.5, 0.0], q01=[-6.0, -2.0, 0.5], q99=[10.0, 0.0, 0.5])


def test_compute_norm_stats_matches_numpy_and_flattens_leading_dims():
    rng = np.random.default_rng(0)
    x = rng.normal([3.0, -2.0], [0.1, 7.0], size=(50, 4, 2))  # (N, H, D): chunks flattened into N·H rows
    s = compute_norm_stats(x)
    flat = x.reshape(-1, 2)
    np.testing.assert_allclose(s.mean, flat.mean(0), rtol=1e-6)
    np.testing.assert_allclose(s.std, flat.std(0), rtol=1e-6)
    np.testing.assert_allclose(s.q01, np.quantile(flat, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(s.q99, np.quantile(flat, 0.99, axis=0), rtol=1e-6)
    assert all(getattr(s, k).dtype == np.float32 and getattr(s, k).shape == (2,) for k in ("mean", "std", "q01", "q99"))


@pytest.mark.parametrize(
    ("values", "match"),
    [(np.zeros(5), "needs an"), (np.zeros((0, 3)), "needs an"), (np.array([[1.0, np.nan]]), "NaN or inf"),
     (np.array([[1.0, np.inf]]), "NaN or inf")],
)  # fmt: skip
def test_compute_norm_stats_refuses_bad_input(values, match):
    with pytest.raises(ValueError, match=match):
        compute_norm_stats(values)


def test_norm_stats_dict_round_trip_and_missing_key():
    back = NormStats.from_dict(STATS.to_dict())
    for k in ("mean", "std", "q01", "q99"):
        np.testing.assert_array_equal(getattr(back, k), getattr(STATS, k))
    d = STATS.to_dict()
    del d["q99"]
    with pytest.raises(ValueError, match=r"missing keys \['q99'\]"):
        NormStats.from_dict(d)


def test_mean_std_mode_is_standardisation_and_zero_std_dims_are_centred_only():
    norm = Normalizer(3, "mean_std")
    norm.set_stats(STATS)
    x = torch.tensor([[6.0, -0.5, 3.5], [2.0, -1.0, 0.5]])
    # dims 0 and 1: (x - mean) / std; dim 2 has std 0: (x - mean), never divided by ~0
    want = torch.tensor([[1.0, 1.0, 3.0], [0.0, 0.0, 0.0]])
    torch.testing.assert_close(norm.normalize(x), want)
    torch.testing.assert_close(norm.unnormalize(want), x)


def test_quantile_mode_maps_q01_q99_to_minus_one_one():
    norm = Normalizer(3, "quantile")
    norm.set_stats(STATS)
    q01, q99 = torch.from_numpy(STATS.q01), torch.from_numpy(STATS.q99)
    out = norm.normalize(torch.stack([q01, q99, (q01 + q99) / 2]))
    # dims 0, 1: [q01, q99] -> [-1, 1]; dim 2 has q01 == q99: centred on it, not scaled
    torch.testing.assert_close(out[:, :2], torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))
    torch.testing.assert_close(out[:, 2], torch.zeros(3))
    x = torch.tensor([[26.0, 1.0, 1.5]])  # outside the quantile range: linear, not clipped
    torch.testing.assert_close(norm.normalize(x), torch.tensor([[3.0, 2.0, 1.0]]))
    torch.testing.assert_close(norm.unnormalize(norm.normalize(x)), x)


def test_identity_mode_ignores_the_statistics():
    norm = Normalizer(3, "identity")
    norm.set_stats(STATS)
    x = torch.randn(4, 2, 3)
    torch.testing.assert_close(norm.normalize(x), x, rtol=0, atol=0)
    torch.testing.assert_close(norm.unnormalize(x), x, rtol=0, atol=0)


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
def test_near_zero_spread_below_eps_is_not_divided(mode):
    tiny = 1e-8
    stats = _stats(mean=[1.0, 1.0], std=[tiny, 1.0], q01=[1.0, 0.0], q99=[1.0 + 2 * tiny, 2.0])
    norm = Normalizer(2, mode, eps=1e-6)
    norm.set_stats(stats)
    assert float(norm.scale[0]) == 1.0  # below eps: pass-through scale
    out = norm.normalize(torch.tensor([[1.5, 1.0]]))
    assert torch.isfinite(out).all() and abs(float(out[0, 0]) - 0.5) < 1e-6


@pytest.mark.parametrize("mode", ["mean_std", "quantile", "identity"])
def test_round_trip_batched_shapes_and_dtypes(mode):
    norm = Normalizer(3, mode)
    norm.set_stats(STATS)
    x = torch.randn(2, 5, 3, dtype=torch.float64) * 10
    y = norm.normalize(x)
    assert y.shape == x.shape and y.dtype == torch.float64
    torch.testing.assert_close(norm.unnormalize(y), x)


def test_statistics_travel_in_the_state_dict():
    src = Normalizer(3, "quantile")
    src.set_stats(STATS)
    dst = Normalizer(3, "quantile")
    assert set(dst.state_dict()) == {"shift", "scale"}
    dst.load_state_dict(src.state_dict())
    x = torch.randn(7, 3)
    torch.testing.assert_close(dst.normalize(x), src.normalize(x), rtol=0, atol=0)


def test_bad_mode_and_dimension_are_refused():
    with pytest.raises(ValueError, match="mean_std, quantile or identity"):
        Normalizer(3, "minmax")
    with pytest.raises(ValueError, match=r"expects \(4,\)"):
        Normalizer(4).set_stats(STATS)


# ---------------------------------------------------------------- end to end: a policy in robot units

ACTION_MEAN = torch.tensor([5.0, -40.0])
ACTION_STD = torch.tensor([0.02, 30.0])  # 3 orders of magnitude apart, far from (0, 1)
STATE_MEAN, STATE_STD = torch.tensor([100.0, -3.0, 0.0]), torch.tensor([10.0, 0.1, 2.0])


def _robot_unit_batch() -> dict:
    batch = make_batch([40, 25, 60, 30], state_dim=3, action_dim=2, chunk=4, seed=3)
    batch["action"] = batch["action"] * ACTION_STD + ACTION_MEAN  # unit-variance targets -> robot units
    batch["state"] = batch["state"] * STATE_STD + STATE_MEAN
    return batch


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
def test_policy_overfits_with_non_identity_stats_and_predicts_robot_units(mode, tmp_path):
    """Statistics of the targets themselves: the network fits unit-scale values and ``predict_action_chunk``
    returns robot units, also after ``save_pretrained`` / ``load_policy``."""
    from pointact.policy import load_policy

    batch = _robot_unit_batch()
    valid = ~batch["action_is_pad"]
    policy = make_policy(VARIANTS["pointact_regression"](action_norm=mode, state_norm=mode))
    policy.set_norm_stats({
        "state": compute_norm_stats(batch["state"].numpy()),
        "action": compute_norm_stats(batch["action"][valid].numpy()),
    })  # fmt: skip
    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    first = None
    for _ in range(150):
        loss, metrics = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first or metrics["loss"]
        if metrics["loss"] < first / 100:
            break
    assert metrics["loss"] < first / 100, (first, metrics)
    assert first < 10, "the loss must be in normalised units (robot units would start at ~1e3)"
    policy.eval()
    for model in (policy, _reloaded(policy, tmp_path, load_policy)):
        pred = model.predict_action_chunk(batch)
        err = (pred - batch["action"]).abs()[valid]  # (n_valid, A)
        # each dimension within 35% of its own spread, in its own units
        assert (err / ACTION_STD).max() < 0.35, (err / ACTION_STD).max()
        # an output left in normalised units would be ~ACTION_MEAN away
        assert (pred.mean(dim=(0, 1)) - ACTION_MEAN).abs().lt(ACTION_STD * 2).all()


def _reloaded(policy, tmp_path, load_policy):
    policy.save_pretrained(tmp_path / "ckpt")
    return load_policy(tmp_path / "ckpt").eval()
