"""The trainer on the real stack: tiny PointACT + tiny Qwen2.5-VL on a tiny real episode store."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pointact.train.trainer import train
from tests.train._store import tiny_pointact_config, write_tiny_store


class SimulatedCrash(RuntimeError):
    pass


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_tiny_store(tmp_path_factory.mktemp("store") / "tiny.zarr")


def _crash_at(step_to_crash):
    def eval_fn(policy, step):
        if step == step_to_crash:
            raise SimulatedCrash(f"simulated crash at step {step}")
        return {"step": float(step)}

    return eval_fn


def test_pointact_interrupted_and_resumed_matches_uninterrupted(store, tmp_path):
    """Dropout, yaw/translation/jitter augmentation, AdamW state and the data order all resume exactly."""
    kw = dict(steps=2, ckpt_every=1, eval_every=2, global_batch_size=2, mixed_precision="no")
    full = train(tiny_pointact_config(store, tmp_path / "full", **kw), eval_fn=_crash_at(-1))
    cfg = tiny_pointact_config(store, tmp_path / "split", **kw)
    with pytest.raises(SimulatedCrash):
        train(cfg, eval_fn=_crash_at(2))  # step 2 ran, its checkpoint never got written
    resumed = train(cfg, resume=True, eval_fn=_crash_at(-1))

    a, b = full.policy.state_dict(), resumed.policy.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=f"{key} differs after resume")

    # the checkpoint is a from_pretrained directory carrying the dataset's normalisation stats
    from pointact.data import compute_dataset_stats
    from pointact.policy import load_policy

    loaded = load_policy(tmp_path / "split/checkpoints/last")
    stats = compute_dataset_stats(store)
    np.testing.assert_allclose(loaded.action_normalizer.shift.numpy(), stats["action"].mean, rtol=1e-6)
    for key, value in loaded.state_dict().items():
        torch.testing.assert_close(value, b[key], rtol=0, atol=0)


@pytest.mark.slow
def test_pointact_bf16_loss_decreases(store, tmp_path):
    cfg = tiny_pointact_config(store, tmp_path, steps=30, ckpt_every=30, log_every=10)
    out = train(cfg)
    rows = (tmp_path / "metrics.jsonl").read_text().splitlines()
    losses = [json.loads(r)["train/loss"] for r in rows]
    assert losses[-1] < losses[0]
    assert out.step == 30


@pytest.mark.slow
def test_gradient_checkpointing_gives_the_same_training(store, tmp_path):
    kw = dict(steps=2, ckpt_every=2, global_batch_size=2, mixed_precision="no", shuffle_orders=False)
    plain = train(tiny_pointact_config(store, tmp_path / "plain", **kw))
    ckpt = train(tiny_pointact_config(store, tmp_path / "ckpt", gradient_checkpointing=True, **kw))
    assert ckpt.policy.expert.grad_ckpt and not plain.policy.expert.grad_ckpt
    a, b = plain.policy.state_dict(), ckpt.policy.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-5, msg=key)
