"""The one inference object (``InferencePolicy``) on a real tiny checkpoint: its actions are bit for bit
the policy's own ``predict_action_chunk`` on the processed batch, the per-env chunk queue replans each
env on its own, a saved directory loads back to the same actions, and a checkpoint without
``processor.json`` is refused with the fix."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pointact.data.config import DataConfig
from pointact.data.inference import InferencePolicy
from pointact.data.processor import build_processor
from tests.serve.tiny_policy import make_observation

CAMERAS = ("corner4", "topview")
S = A = 4
H, N_EXEC = 4, 2


@pytest.fixture(scope="module")
def model():
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy
    from pointact.policy.normalize import compute_norm_stats

    torch.manual_seed(0)
    cfg = PointACTConfig.tiny(state_dim=S, action_dim=A, chunk_size=H, n_action_steps=N_EXEC,
                              point_cloud=PointCloudConfig(cameras=CAMERAS, voxel_size_m=0.02, max_points=256))
    policy = make_policy(cfg).eval()
    rng = np.random.default_rng(0)
    policy.set_norm_stats({"state": compute_norm_stats(rng.normal(1.0, 2.0, (64, S))),
                           "action": compute_norm_stats(rng.normal(-20.0, 3.0, (64, A)))})
    return InferencePolicy(policy, build_processor(cfg, DataConfig(vlm_cameras=CAMERAS)))


def _observations(seed: int, n: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [make_observation(rng, cameras=CAMERAS, state_dim=S) for _ in range(n)]


def _direct(model, observations) -> np.ndarray:
    """The policy called directly on the processed batch: the reference every action must equal bit for bit."""
    return model.policy.predict_action_chunk(model.batch(observations)).float().numpy()


def test_predict_and_select_action_are_the_policy_on_the_processed_batch_bit_for_bit(model):
    obs = _observations(1, 3)
    want = _direct(model, obs)
    got = model.predict(obs)
    assert got.dtype == np.float32 and got.shape == (3, H, A)
    assert got.tobytes() == want.tobytes()
    model.reset(3)
    steps = [model.select_action(obs) for _ in range(N_EXEC)]
    for k, actions in enumerate(steps):
        assert actions.dtype == np.float32 and actions.tobytes() == np.ascontiguousarray(want[:, k]).tobytes()
    assert model.action_queue.chunks == [1, 1, 1]


def test_each_env_replans_on_its_own_and_only_its_observation_is_read(model):
    first, second = _observations(2, 3), _observations(3, 3)
    chunk1, chunk2 = _direct(model, first), _direct(model, second)
    model.reset(3)
    a = model.select_action(first, [0, 1, 2])  # every env starts: one batched prediction
    np.testing.assert_array_equal(a, chunk1[:, 0])
    # env 1 sits out a step; None stands for an observation that must not be read (it would fail to batch)
    b = model.select_action([second[0], None, second[2]], [0, 2])
    np.testing.assert_array_equal(b[[0, 2]], chunk1[[0, 2], 1])
    assert not b[1].any()  # a row not acted for is 0
    # envs 0 and 2 spent their chunk and replan on their new observations; env 1 still has one action queued
    c = model.select_action([second[0], None, second[2]], [0, 1, 2])
    want = _direct(model, [second[0], second[2]])
    np.testing.assert_array_equal(c[[0, 2]], want[:, 0])
    np.testing.assert_array_equal(c[1], chunk1[1, 1])
    assert model.action_queue.chunks == [2, 1, 2]
    model.reset(3, n_action_steps=1)  # a new episode replans from the first step, at the override
    np.testing.assert_array_equal(model.select_action(second), chunk2[:, 0])
    np.testing.assert_array_equal(model.select_action(first), chunk1[:, 0])
    assert model.action_queue.chunks == [2, 2, 2]


def test_a_training_mode_policy_predicts_in_eval_mode_and_keeps_training(model):
    obs = _observations(4, 2)
    want = model.predict(obs)
    model.policy.train()
    try:
        assert model.predict(obs).tobytes() == want.tobytes()
        assert model.policy.training  # the trainer's policy is left as it was
    finally:
        model.policy.eval()


def test_saved_directory_loads_back_to_the_same_actions(model, tmp_path):
    model.save_pretrained(tmp_path / "ckpt")
    assert {p.name for p in (tmp_path / "ckpt").iterdir()} >= {"config.json", "model.safetensors", "processor.json"}
    back = InferencePolicy.from_checkpoint(tmp_path / "ckpt")
    assert back.processor == model.processor and not back.policy.training
    obs = _observations(5, 2)
    assert back.predict(obs).tobytes() == model.predict(obs).tobytes()


def test_checkpoint_errors_say_how_to_fix_them(model, tmp_path):
    from pointact.policy.processor import ProcessorMismatchError

    with pytest.raises(ValueError, match=r"not a checkpoint directory \(no config.json\)"):
        InferencePolicy.from_checkpoint(tmp_path)
    ckpt = tmp_path / "ckpt"
    model.policy.save_pretrained(ckpt)  # the policy alone, no processor.json
    with pytest.raises(ValueError, match=r"processor.json is missing.*write_processor\(.*build_processor\("):
        InferencePolicy.from_checkpoint(ckpt)
    d = model.processor.to_dict()
    d["action_dim"] = A + 1
    (ckpt / "processor.json").write_text(json.dumps(d))
    with pytest.raises(ProcessorMismatchError, match=rf"action_dim: processor.json has {A + 1}, config.json has {A}"):
        InferencePolicy.from_checkpoint(ckpt)


def test_a_chunk_function_acts_through_the_same_queue():
    from pointact.eval.rollout import ChunkFunctionPolicy

    calls: list[int] = []

    def fn(observations):
        calls.append(len(observations))
        return np.stack([np.arange(H * 2, dtype=np.float32).reshape(H, 2) + o["k"] for o in observations])

    policy = ChunkFunctionPolicy(fn, N_EXEC)
    policy.reset(2)
    obs = [{"k": 0.0}, {"k": 10.0}]
    np.testing.assert_array_equal(policy.select_action(obs), [[0, 1], [10, 11]])
    np.testing.assert_array_equal(policy.select_action(obs), [[2, 3], [12, 13]])
    np.testing.assert_array_equal(policy.select_action(obs), [[0, 1], [10, 11]])
    assert calls == [2, 2] and policy.action_queue.chunks == [2, 2]
    bad = ChunkFunctionPolicy(lambda observations: np.zeros((1, H, 2), np.float32), N_EXEC)
    bad.reset(2)
    with pytest.raises(ValueError, match=r"one \(H, A\) chunk per observation, \(B=2, H, A\); got \(1, 4, 2\)"):
        bad.select_action(obs)
