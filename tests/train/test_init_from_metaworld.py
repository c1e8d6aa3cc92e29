"""``pointact train NAME --init_from CKPT`` on real Meta-World data: a policy trained on one task mix
(reach + button-press-topdown, state = hand xyz + gripper, action = xyz delta + gripper) is fine-tuned on
another task (drawer-close) recorded with another layout (state + an episode-phase column, action = xyz
delta only). Real simulator, real store, real trainer and a real ``pointact train`` process."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

pytest.importorskip("metaworld")

from pointact.data.store import EpisodeWriter, StoreMetadata
from pointact.envs.metaworld import MetaWorldEnvConfig
from pointact.envs.metaworld.collect import CollectConfig, iter_expert_episodes, write_episodes

pytestmark = pytest.mark.sim

#: one camera: the cloud of `metaworld_demo_topview` reads every depth camera of the store
ENV = MetaWorldEnvConfig(image_size=32, cameras=("corner4",), max_episode_steps=150)
REPO = Path(__file__).resolve().parents[2]


def _with_other_layout(ep):
    """State (T, 5) = hand xyz + gripper + episode phase in [0, 1]; action (T, 3) = xyz delta (no gripper)."""
    phase = np.linspace(0.0, 1.0, ep.length, dtype=np.float32)[:, None]
    return dataclasses.replace(ep, state=np.concatenate([ep.state, phase], 1), action=ep.action[:, :3].copy())


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("mw")
    mix = CollectConfig(tasks=("reach", "button-press-topdown"), episodes_per_task=1, workers=1, env=ENV)
    write_episodes(iter_expert_episodes(mix, progress=False), root / "mix", env_cfg=ENV)
    other = CollectConfig(tasks=("drawer-close",), episodes_per_task=1, seed=3, workers=1, env=ENV)
    md = StoreMetadata(fps=80, env="metaworld", cameras=["corner4"], image_hw={"corner4": [32, 32]},
                       has_depth=["corner4"], depth_unit="mm", state_dim=5, action_dim=3,
                       state_space="hand xyz (m) + gripper opening + episode phase", action_space="hand xyz delta")
    with EpisodeWriter(root / "other", md) as writer:
        for ep in map(_with_other_layout, iter_expert_episodes(other, progress=False)):
            writer.add_episode([ep.observation(t) for t in range(ep.length)], ep.action, ep.instruction,
                               success=ep.success, task=ep.task, seed=ep.seed)
    return root


def _overrides(root: Path, store: str, out: str) -> list[str]:
    return [f"--data.root={root / store}", f"--output_dir={root / out}", f"--vlm_cache_dir={root / 'vlm'}",
            "--steps=2", "--global_batch_size=4", "--num_workers=0", "--logger=none", "--ckpt_every=2",
            "--schedule.warmup_steps=1", "--log_every=1"]


@pytest.fixture(scope="module")
def source_checkpoint(stores):
    from pointact.train.experiments import get_config
    from pointact.train.trainer import train

    result = train(get_config("metaworld_demo_topview", _overrides(stores, "mix", "src")), progress=False)
    return result.last_checkpoint


def test_fine_tune_onto_another_layout_keeps_the_expert(stores, source_checkpoint):
    from pointact.policy import make_policy
    from pointact.train.experiments import get_config
    from pointact.train.init_from import init_from_checkpoint
    from pointact.train.trainer import _policy_config_for_training, build_training_data

    args = [*_overrides(stores, "other", "ft"), "--policy.state_dim=5", "--policy.action_dim=3",
            f"--init_from={source_checkpoint}"]
    cfg = get_config("metaworld_demo_topview", args)

    # step 0, built exactly as the trainer builds it: the expert is the checkpoint's, bit for bit
    dataset, _, stats = build_training_data(cfg)
    torch.manual_seed(cfg.seed)
    policy = make_policy(_policy_config_for_training(cfg))
    from pointact.data import compute_feature_stats

    policy.set_norm_stats({**stats, "feat": compute_feature_stats(dataset)})
    report = init_from_checkpoint(policy, cfg.init_from, train_config=cfg.to_dict())
    src = load_file(str(Path(source_checkpoint) / "model.safetensors"))
    own = policy.state_dict()
    expert = [k for k in report.kept if k.startswith("expert.") and not k.startswith("expert.state_mlp")]
    assert len(expert) > 50
    for key in report.kept:
        assert torch.equal(own[key], src[key]), key
    assert {"expert.state_mlp.0.weight", "head.mlp.0.weight"} <= set(report.reinitialised)
    assert "state_dim: 4 -> 5" in report.groups["state"] and "action_dim: 4 -> 3" in report.groups["action"]
    np.testing.assert_allclose(own["action_normalizer.shift"].numpy(), stats["action"].mean, rtol=1e-6)

    # the user's path: a real `pointact train ... --init_from CKPT` process
    proc = subprocess.run([sys.executable, "-m", "pointact.cli.main", "train", "metaworld_demo_topview", *args],
                          cwd=REPO, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    assert proc.returncode == 0, proc.stderr[-3000:]
    written = json.loads((stores / "ft" / "init_from.json").read_text())
    assert written["kept"] == report.kept and written["reinitialised"] == report.reinitialised
    assert written["counts"]["dropped"] == len(report.dropped) > 0
    assert "init_from" in proc.stderr  # the log line naming what was kept / re-initialised
    tuned = load_file(str(stores / "ft" / "checkpoints" / "last" / "model.safetensors"))
    # two AdamW steps (lr <= 1e-3) move a kept tensor by ~lr per element; a fresh init would be O(0.1) away
    for key in expert:
        assert (tuned[key] - src[key]).abs().max() < 5e-3, key
    assert tuned["head.mlp.0.weight"].shape == own["head.mlp.0.weight"].shape


def test_init_from_a_gr00t_checkpoint_is_refused_by_the_cli(stores, source_checkpoint, tmp_path):
    from pointact.policy import Gr00tConfig, make_policy

    cfg = json.loads((Path(source_checkpoint) / "config.json").read_text())
    gr00t = make_policy(Gr00tConfig.tiny(state_dim=4, action_dim=4, vlm=None, vlm_token_dim=cfg["vlm_proj_dim"]))
    ckpt = gr00t.save_pretrained(tmp_path / "gr00t")
    args = [*_overrides(stores, "mix", "bad"), f"--init_from={ckpt}"]
    proc = subprocess.run([sys.executable, "-m", "pointact.cli.main", "train", "metaworld_demo_topview", *args],
                          cwd=REPO, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    assert proc.returncode == 2
    assert "the checkpoint is a 'gr00t' policy, this experiment trains a 'pointact' policy" in proc.stderr
