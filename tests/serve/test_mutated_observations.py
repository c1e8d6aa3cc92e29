"""Mutated observations against a real tiny PointACT behind the checkpoint runner: every frame either
gets an :class:`ObservationError` (the server's "invalid request") or finite actions — never another
exception (an internal error, close 1011) and never NaN / inf actions."""

from __future__ import annotations

import numpy as np
import pytest

from pointact.serve import ObservationError, validate_observation
from tests.serve.tiny_policy import make_observation

CAMERAS = ("corner4", "topview")
S = A = 4
N_FRAMES = 40
VALUES = (0.0, -1.0, 1e-30, 1e3, -1e5, 1e8, 3e38, -3e38, np.nan, np.inf, -np.inf)


@pytest.fixture(scope="module")
def runner():
    import torch

    from pointact.data.config import DataConfig
    from pointact.data.inference import InferencePolicy
    from pointact.data.processor import build_processor
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy
    from pointact.serve.policy_runner import PolicyCheckpointRunner

    torch.manual_seed(0)
    cloud = PointCloudConfig(cameras=CAMERAS, voxel_size_m=0.02, max_points=256)
    policy = make_policy(PointACTConfig.tiny(state_dim=S, action_dim=A, point_cloud=cloud)).eval()
    return PolicyCheckpointRunner(InferencePolicy(policy, build_processor(policy.config, DataConfig(vlm_cameras=CAMERAS))))


def _float_leaves(obs: dict, path: tuple = ()):
    for key, value in obs.items():
        if isinstance(value, dict):
            yield from _float_leaves(value, (*path, key))
        elif isinstance(value, np.ndarray) and value.dtype.kind == "f":
            yield (*path, key)


def _mutate(obs: dict, rng: np.random.Generator) -> None:
    """Set one to three random elements of the float arrays to extreme, zero or non-finite values
    (replaced, or multiplied into the old value)."""
    leaves = list(_float_leaves(obs))
    for _ in range(int(rng.integers(1, 4))):
        *parents, key = leaves[int(rng.integers(len(leaves)))]
        holder = obs
        for p in parents:
            holder = holder[p]
        arr = holder[key]
        idx = tuple(int(rng.integers(0, n)) for n in arr.shape)
        value = VALUES[int(rng.integers(len(VALUES)))]
        with np.errstate(all="ignore"):
            arr[idx] = value * arr[idx] if rng.random() < 0.5 else value


def test_every_mutated_frame_is_refused_clearly_or_answered_with_finite_actions(runner):
    rng = np.random.default_rng(2026)
    outcomes = {"refused": 0, "answered": 0}
    for i in range(N_FRAMES):
        obs = make_observation(rng, cameras=CAMERAS, state_dim=S, use_points=bool(i % 2))
        _mutate(obs, rng)
        try:
            actions = runner.check_actions(runner.infer(validate_observation(obs, runner.spec))["actions"])
        except ObservationError:
            outcomes["refused"] += 1
            continue
        assert np.isfinite(actions).all()
        outcomes["answered"] += 1
    assert outcomes["refused"] > 0 and outcomes["answered"] > 0, outcomes  # both paths are exercised
