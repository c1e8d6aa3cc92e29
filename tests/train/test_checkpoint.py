"""Checkpoints: atomic writes, corruption detection, good checkpoints never lost."""

from __future__ import annotations

import json

import pytest
import torch

from pointact.train import checkpoint as ckpt_mod
from pointact.train.checkpoint import CheckpointError, load_training_state, verify_checkpoint
from pointact.train.trainer import train
from tests.train._tiny import TinyDataset, TinyPolicy, tiny_collate, tiny_train_config


def _run(cfg, **kw):
    torch.manual_seed(0)
    return train(cfg, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate, **kw)


def _snapshot(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_corrupt_last_checkpoint_gives_clear_error_and_touches_nothing(tmp_path):
    cfg = tiny_train_config(tmp_path)
    _run(cfg)
    weights = tmp_path / "checkpoints/step_00000006/model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-10] ^= 0xFF  # flip bits in the stored tensors
    weights.write_bytes(bytes(data))
    before = _snapshot(tmp_path / "checkpoints")
    with pytest.raises(CheckpointError, match=r"step_00000006 is corrupt: model.safetensors does not match"):
        _run(tiny_train_config(tmp_path, steps=9), resume=True)
    assert _snapshot(tmp_path / "checkpoints") == before
    # the older good checkpoint still resumes
    verify_checkpoint(tmp_path / "checkpoints/step_00000003")
    out = _run(tiny_train_config(tmp_path, steps=9), resume_from=tmp_path / "checkpoints/step_00000003")
    assert out.step == 9


@pytest.mark.parametrize("damage", ["truncate_optimizer", "delete_manifest", "delete_rng", "garbage_state"])
def test_damaged_checkpoints_are_refused(tmp_path, damage):
    cfg = tiny_train_config(tmp_path, steps=3)
    _run(cfg)
    path = tmp_path / "checkpoints/last"
    if damage == "truncate_optimizer":
        f = path / "training_state/optimizer.pt"
        f.write_bytes(f.read_bytes()[:100])
    elif damage == "delete_manifest":
        (path / "manifest.json").unlink()
    elif damage == "delete_rng":
        (path / "training_state/rng.pt").unlink()
    else:
        (path / "training_state/state.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"corrupt|incomplete"):
        load_training_state(path)


def test_missing_checkpoint_says_how_to_start(tmp_path):
    with pytest.raises(CheckpointError, match="without --resume"):
        _run(tiny_train_config(tmp_path), resume=True)


def test_interrupted_write_leaves_no_partial_checkpoint(tmp_path, monkeypatch):
    """A write interrupted mid-way (here: KeyboardInterrupt while saving the optimiser) changes nothing visible."""
    cfg = tiny_train_config(tmp_path, steps=3)
    _run(cfg)
    good = _snapshot(tmp_path / "checkpoints")
    real_save = torch.save

    def interrupted_save(obj, f, *a, **k):
        if str(f).endswith("optimizer.pt"):
            real_save(obj, f, *a, **k)
            with open(f, "r+b") as fh:  # half-written file, then the interrupt arrives
                fh.truncate(50)
            raise KeyboardInterrupt
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(ckpt_mod.torch, "save", interrupted_save)
    with pytest.raises(KeyboardInterrupt):
        _run(tiny_train_config(tmp_path, steps=6), resume=True)
    monkeypatch.setattr(ckpt_mod.torch, "save", real_save)

    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["best", "last", "step_00000003"], names  # no step_6, no temp dir left
    assert _snapshot(tmp_path / "checkpoints") == good
    state = load_training_state(tmp_path / "checkpoints/last")
    assert state.state["step"] == 3


def test_stale_temp_dir_from_a_killed_process_is_ignored_and_removed(tmp_path):
    cfg = tiny_train_config(tmp_path, steps=3)
    _run(cfg)
    stale = tmp_path / "checkpoints/.tmp-step_00000006"
    stale.mkdir()
    (stale / "model.safetensors").write_bytes(b"partial")
    out = _run(tiny_train_config(tmp_path, steps=6), resume=True)
    assert out.step == 6
    assert not stale.exists()
    manifest = json.loads((tmp_path / "checkpoints/last/manifest.json").read_text())
    assert manifest["step"] == 6


def test_best_checkpoint_survives_pruning(tmp_path):
    scores = {2: 0.9, 4: 0.1, 6: 0.2, 8: 0.3}

    def eval_fn(policy, step):
        return {"success_rate": scores[step]}

    cfg = tiny_train_config(
        tmp_path, steps=8, ckpt_every=2, eval_every=2, keep_last_n=2, best_metric="eval/success_rate", best_mode="max"
    )
    _run(cfg, eval_fn=eval_fn)
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["best", "last", "step_00000002", "step_00000006", "step_00000008"]
    assert (tmp_path / "checkpoints/best").resolve().name == "step_00000002"
    best = load_training_state(tmp_path / "checkpoints/best").state["best"]
    assert best == {"metric": "eval/success_rate", "mode": "max", "value": 0.9, "step": 2}


def test_resume_without_last_link_uses_newest_complete_checkpoint(tmp_path):
    """A crash between the checkpoint rename and the `last` switch loses nothing."""
    _run(tiny_train_config(tmp_path, steps=6))
    (tmp_path / "checkpoints/last").unlink()
    out = _run(tiny_train_config(tmp_path, steps=7), resume=True)
    assert out.step == 7
    assert load_training_state(tmp_path / "checkpoints/last").state["step"] == 7


def test_gradient_checkpointing_switch_reaches_the_policy_config():
    from pointact.train.experiments import get_config
    from pointact.train.trainer import _policy_config_for_training

    cfg = get_config("metaworld_demo", ["--gradient_checkpointing"])
    assert cfg.policy.gradient_checkpointing is False  # the experiment's policy config is left as is
    assert _policy_config_for_training(cfg).gradient_checkpointing is True


def test_nan_loss_stops_before_checkpointing_it(tmp_path):
    class GoesNaN(TinyPolicy):
        calls = 0

        def forward(self, batch):
            loss, metrics = super().forward(batch)
            GoesNaN.calls += 1
            return (loss * float("nan") if GoesNaN.calls >= 5 else loss), metrics

    cfg = tiny_train_config(tmp_path)
    with pytest.raises(FloatingPointError, match="loss is nan at step 5"):
        train(cfg, policy=GoesNaN(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate)
    assert (tmp_path / "checkpoints/last").resolve().name == "step_00000003"


def test_a_policy_without_the_protocol_members_is_refused_by_name(tmp_path):
    """``train(policy=...)`` checks the TrainablePolicy members up front (no duck-typing mid-run)."""
    from pointact.train import TrainablePolicy

    cfg = tiny_train_config(tmp_path)
    assert isinstance(TinyPolicy(cfg.policy), TrainablePolicy)
    with pytest.raises(TypeError, match=r"Linear cannot be trained: it has no .*load_checkpoint_weights, save_pretrained"):
        train(cfg, policy=torch.nn.Linear(2, 2), dataset=TinyDataset(), collate_fn=tiny_collate)
    assert not (tmp_path / "checkpoints").exists()
