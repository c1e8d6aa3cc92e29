"""The trainer on the real stack: tiny PointACT + tiny Qwen2.5-VL on a tiny real episode store."""

from __future__ import annotations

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
def test_trainer_matches_a_hand_written_loop(store, tmp_path):
    """Full-dataset batches, constant lr, no clipping / decay / model randomness: the trainer's weights equal
    those of a plain ``loss.backward(); AdamW.step()`` loop (the batch order differs: PointACT is batch-invariant)."""
    from pointact.data import collate_samples, compute_dataset_stats, make_dataset
    from pointact.policy import make_policy
    from pointact.train.overrides import apply_overrides

    cfg = tiny_pointact_config(store, tmp_path, steps=3, ckpt_every=3, global_batch_size=18, dropout=0.0,
                               shuffle_orders=False, mixed_precision="no")
    cfg = apply_overrides(cfg, ["--data.augment.enabled=false", "--schedule.decay=constant",
                                "--schedule.warmup_steps=0", "--optim.weight_decay=0", "--optim.grad_clip_norm=0"])
    out = train(cfg)

    ds = make_dataset(cfg.data, train=True)  # point sub-sampling still draws from the per-(epoch, index) RNG
    assert len(ds) == 18
    torch.manual_seed(cfg.seed)
    ref = make_policy(cfg.policy)
    ref.set_norm_stats(compute_dataset_stats(store))
    ref.train()
    init = {k: v.clone() for k, v in ref.state_dict().items()}
    opt = torch.optim.AdamW([p for p in ref.parameters() if p.requires_grad], lr=cfg.optim.lr,
                            betas=cfg.optim.betas, eps=cfg.optim.eps, weight_decay=0.0)
    for step in range(3):
        ds.set_epoch(step)  # a global batch of 18 = one epoch per step
        loss, _ = ref(collate_samples([ds[i] for i in range(len(ds))]))
        loss.backward()
        opt.step()
        opt.zero_grad()
    trained = out.policy.state_dict()
    # Adam turns float noise on (near-)zero gradients (e.g. attention key biases) into steps of up to lr:
    # a few elements differ by <= 0.1 lr; typical weights agree to ~1e-8.
    diffs = []
    for key, value in ref.state_dict().items():
        torch.testing.assert_close(trained[key], value, rtol=0, atol=0.1 * cfg.optim.lr, msg=key)
        diffs.append(float((trained[key].float() - value.float()).abs().max()))
    assert float(np.median(diffs)) < 1e-6
    assert max(float((ref.state_dict()[k].float() - init[k].float()).abs().max()) for k in init) > 1e-3


@pytest.mark.slow
def test_gradient_checkpointing_gives_the_same_training(store, tmp_path):
    kw = dict(steps=2, ckpt_every=2, global_batch_size=2, mixed_precision="no", shuffle_orders=False)
    plain = train(tiny_pointact_config(store, tmp_path / "plain", **kw))
    ckpt = train(tiny_pointact_config(store, tmp_path / "ckpt", gradient_checkpointing=True, **kw))
    assert ckpt.policy.expert.grad_ckpt and not plain.policy.expert.grad_ckpt
    a, b = plain.policy.state_dict(), ckpt.policy.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-5, msg=key)
