"""The training-checkpoint reader turns every damaged file into a CheckpointError that names it."""

from __future__ import annotations

import json

import pytest
import torch

from pointact.train.checkpoint import CheckpointError, load_training_state
from pointact.train.trainer import train
from tests.train._tiny import TinyDataset, TinyPolicy, tiny_collate, tiny_train_config


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    cfg = tiny_train_config(root, steps=3)
    torch.manual_seed(0)
    train(cfg, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate)
    return root, cfg


@pytest.mark.parametrize("files", [[], {"model.safetensors": [1, 2]}, {"model.safetensors": {"size": 1}}])
def test_malformed_manifest_is_a_checkpoint_error(run_dir, tmp_path, files):
    import shutil

    root, _ = run_dir
    ckpt = tmp_path / "ckpt"
    shutil.copytree((root / "checkpoints/last").resolve(), ckpt)
    (ckpt / "manifest.json").write_text(json.dumps({"format_version": 1, "step": 3, "files": files}))
    with pytest.raises(CheckpointError, match=r"incomplete or corrupt: cannot read manifest\.json"):
        load_training_state(ckpt)


def test_truncated_weights_name_the_file(run_dir, tmp_path):
    """Weights damaged before the manifest was written (its hashes match): resuming goes through the policy's
    own reader (the one of load_policy) and still names the file."""
    import hashlib
    import shutil

    root, cfg = run_dir
    ckpt = tmp_path / "ckpt"
    shutil.copytree((root / "checkpoints/last").resolve(), ckpt)
    weights = ckpt / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:40])
    manifest = json.loads((ckpt / "manifest.json").read_text())
    manifest["files"]["model.safetensors"] = {"size": 40, "sha256": hashlib.sha256(weights.read_bytes()).hexdigest()}
    (ckpt / "manifest.json").write_text(json.dumps(manifest))
    resumed = tiny_train_config(tmp_path / "resumed", steps=4)
    with pytest.raises(CheckpointError, match=rf"cannot resume from {ckpt}: .*{weights} cannot be read \(SafetensorError.*older checkpoint"):
        train(resumed, resume_from=ckpt, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate)
    assert not (tmp_path / "resumed" / "checkpoints").exists()  # nothing written
