"""Exact resume: an interrupted-and-resumed run ends with the same weights as an uninterrupted one."""

from __future__ import annotations

import pytest
import torch

from pointact.train.checkpoint import CheckpointError
from pointact.train.config import OptimConfig
from pointact.train.trainer import train
from tests.train._tiny import TinyDataset, TinyPolicy, state_dict_of, tiny_collate, tiny_train_config


class SimulatedCrash(RuntimeError):
    pass


INIT_SEED = 123


def _fresh_policy(cfg):
    """The policy every run starts from: built from a re-seeded generator, whatever ran before."""
    torch.manual_seed(INIT_SEED)
    return TinyPolicy(cfg.policy)


def _run(cfg, *, resume=False, eval_fn=None):
    return train(
        cfg,
        resume=resume,
        policy=_fresh_policy(cfg),  # the trainer must not depend on the caller's RNG state
        dataset=TinyDataset(),
        collate_fn=tiny_collate,
        eval_fn=eval_fn,
    )


def _crash_at(step_to_crash):
    def eval_fn(policy, step):
        if step == step_to_crash:
            raise SimulatedCrash(f"simulated crash at step {step}")
        return {"score": float(step)}

    return eval_fn


def _eval_ok(policy, step):
    torch.rand(3)  # consumes RNG: must not perturb the training stream
    return {"score": float(step)}


@pytest.mark.parametrize(("mixed_precision", "grad_accum_steps"), [("bf16", 1), ("no", 2)])
def test_interrupted_and_resumed_run_matches_uninterrupted(tmp_path, mixed_precision, grad_accum_steps):
    # lr 1e-2 (not the default 5e-5): the weights move by far more than the tolerance of the comparison
    kw = dict(mixed_precision=mixed_precision, grad_accum_steps=grad_accum_steps, eval_every=2, optim=OptimConfig(lr=1e-2))
    full = _run(tiny_train_config(tmp_path / "full", **kw), eval_fn=_eval_ok)

    cfg = tiny_train_config(tmp_path / "split", **kw)
    with pytest.raises(SimulatedCrash):
        _run(cfg, eval_fn=_crash_at(4))  # checkpoint at 3, crash during step-4 evaluation
    assert (tmp_path / "split/checkpoints/last").resolve().name == "step_00000003"
    resumed = _run(cfg, resume=True, eval_fn=_eval_ok)

    assert resumed.step == full.step == 6
    a, b = state_dict_of(full.policy), state_dict_of(resumed.policy)
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=f"weight {key} differs after resume")
    # the weights moved from the very initialisation both runs started from (else the comparison proves nothing)
    fresh = state_dict_of(_fresh_policy(cfg))
    moved = max(float((fresh[k] - a[k]).abs().max()) for k in a if fresh[k].is_floating_point())
    assert moved > 1e-2, f"training moved no weight from the initialisation (max |delta| {moved:.2e})"
    assert resumed.metrics["train/loss"] == pytest.approx(full.metrics["train/loss"], abs=1e-6)


def test_resume_refuses_other_config_and_keeps_checkpoints(tmp_path):
    cfg = tiny_train_config(tmp_path)
    _run(cfg)
    before = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    other = tiny_train_config(tmp_path, seed=1, steps=8)
    with pytest.raises(CheckpointError, match=r"another configuration(.|\n)*seed: 0 != 1"):
        _run(other, resume=True)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == before


def test_fresh_run_refuses_directory_with_checkpoints(tmp_path):
    cfg = tiny_train_config(tmp_path)
    _run(cfg)
    with pytest.raises(ValueError, match="pass --resume"):
        _run(cfg)


def test_resume_can_extend_a_finished_run(tmp_path):
    cfg = tiny_train_config(tmp_path, steps=6)
    _run(cfg)
    longer = tiny_train_config(tmp_path, steps=9)
    out = _run(longer, resume=True)
    assert out.step == 9
    assert (tmp_path / "checkpoints/last").resolve().name == "step_00000009"


def test_checkpoint_is_a_from_pretrained_directory(tmp_path):
    cfg = tiny_train_config(tmp_path)
    out = _run(cfg)
    loaded = TinyPolicy.from_pretrained(tmp_path / "checkpoints/last")
    for k, v in state_dict_of(out.policy).items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0)
    # keep_last_n=2: steps 3 and 6 remain, and best points at an existing one
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["best", "last", "step_00000003", "step_00000006"]
    assert (tmp_path / "checkpoints/best").resolve().exists()


def test_sigterm_checkpoints_the_current_step_and_resume_is_exact(tmp_path):
    """Cluster preemption: SIGTERM mid-run -> checkpoint at that step, return, resume gives the same weights."""
    import os
    import signal

    full = _run(tiny_train_config(tmp_path / "full", eval_every=1), eval_fn=_eval_ok)

    def preempt_at_4(policy, step):
        if step == 4:
            os.kill(os.getpid(), signal.SIGTERM)
        return _eval_ok(policy, step)

    cfg = tiny_train_config(tmp_path / "split", eval_every=1)
    before = signal.getsignal(signal.SIGTERM)
    first = _run(cfg, eval_fn=preempt_at_4)
    assert first.stopped_early and first.step == 4
    assert signal.getsignal(signal.SIGTERM) is before  # handler restored
    assert (tmp_path / "split/checkpoints/last").resolve().name == "step_00000004"  # ckpt_every=3, yet saved
    resumed = _run(cfg, resume=True, eval_fn=_eval_ok)
    assert not resumed.stopped_early and resumed.step == 6
    a, b = state_dict_of(full.policy), state_dict_of(resumed.policy)
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=key)
