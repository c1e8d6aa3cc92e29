"""Server-side reuse of the frozen VLM's tokens (``pointact serve --vlm-reuse-s``), on a real checkpoint runner."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from pointact.data.inference import InferencePolicy
from pointact.serve.policy_runner import PolicyCheckpointRunner
from pointact.serve.vlm_reuse import VLMTokenReuse
from tests.serve.tiny_policy import make_observation

CAMERAS = ("corner4",)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from pointact.data.config import DataConfig
    from pointact.data.processor import build_processor
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy

    torch.manual_seed(0)
    cfg = PointACTConfig.tiny(state_dim=4, action_dim=4, point_cloud=PointCloudConfig(cameras=CAMERAS))
    policy = make_policy(cfg)
    directory = tmp_path_factory.mktemp("ckpt")
    InferencePolicy(policy, build_processor(cfg, DataConfig(vlm_cameras=CAMERAS))).save_pretrained(directory)
    return directory


def _runner(checkpoint):
    return PolicyCheckpointRunner(InferencePolicy.from_checkpoint(checkpoint))


def test_tokens_are_reused_until_the_instruction_changes_or_they_age(checkpoint):
    plain, reusing = _runner(checkpoint), _runner(checkpoint)
    reusing.vlm_reuse = VLMTokenReuse(max_age_s=600.0)
    rng = np.random.default_rng(0)
    first = make_observation(rng, cameras=CAMERAS, state_dim=4, instruction="open the drawer")
    later = make_observation(rng, cameras=CAMERAS, state_dim=4, instruction="open the drawer")  # new images, state

    np.testing.assert_array_equal(reusing.infer(first)["actions"], plain.infer(first)["actions"])
    # same instruction within max_age: the first images' tokens, the new state and cloud (the expert ran)
    reused = reusing.infer(later)["actions"]
    assert reusing.vlm_reuse.hits == 1 and reusing.vlm_reuse.misses == 1
    assert not np.array_equal(reused, plain.infer(first)["actions"])
    assert not np.array_equal(reused, plain.infer(later)["actions"])  # the VLM did not see the new images

    other = {**later, "instruction": "close the drawer"}
    np.testing.assert_array_equal(reusing.infer(other)["actions"], plain.infer(other)["actions"])
    assert reusing.vlm_reuse.misses == 2
    reusing.vlm_reuse.max_age_s = 0.05
    time.sleep(0.1)  # older than max_age_s: encoded again, from the current images
    aged = {**first, "instruction": "close the drawer"}
    np.testing.assert_array_equal(reusing.infer(aged)["actions"], plain.infer(aged)["actions"])
    assert reusing.vlm_reuse.misses == 3
    reusing.reset()  # a new episode encodes again
    reusing.infer({**later, "instruction": "close the drawer"})
    assert reusing.vlm_reuse.misses == 4


def test_max_age_must_be_positive():
    with pytest.raises(ValueError, match="max_age_s must be > 0"):
        VLMTokenReuse(0.0)
