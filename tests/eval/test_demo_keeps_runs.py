"""`pointact demo` / `pointact bench ablation` never delete a user's training run unasked: a run of
another config (after an upgrade changed a default, say) is kept beside the new one; ``--force``
replaces."""

from __future__ import annotations

from pathlib import Path

from pointact.eval.demo import stage_train
from pointact.train.experiments import get_config


def _cfg(store: Path, out: Path, lr: str):
    return get_config("metaworld_demo", [
        f"--data.root={store}", f"--output_dir={out}", "--vlm_cache_dir=", "--steps=1", "--schedule.warmup_steps=0",
        "--global_batch_size=2", "--policy.point_cloud.max_points=64", "--logger=none", "--num_workers=0",
        "--cpu", f"--optim.lr={lr}", "--policy.point_cloud.workspace_min=-1,-1,-1",
        "--policy.point_cloud.workspace_max=1,1,1",
    ])  # fmt: skip


def test_a_changed_config_keeps_the_finished_run_beside_the_new_one(tmp_path):
    from tests.train._store import write_tiny_store

    store = write_tiny_store(tmp_path / "mw.zarr", cams=("corner4", "corner"), gripper_action=True)
    run = tmp_path / "train"
    first = stage_train(_cfg(store, run, "1e-3"), force=False, progress=False)
    weights = (first / "model.safetensors").read_bytes()

    stage_train(_cfg(store, run, "2e-3"), force=False, progress=False)  # a result-changing field differs
    kept = tmp_path / "train.previous-1"
    assert (kept / "checkpoints" / "last" / "model.safetensors").read_bytes() == weights  # the old run, whole
    assert '"lr": 0.001' in (kept / "train_config.json").read_text()
    assert '"lr": 0.002' in (run / "train_config.json").read_text()

    again = stage_train(_cfg(store, run, "2e-3"), force=False, progress=False)  # the same config: reused
    assert again == run / "checkpoints" / "last" and not (tmp_path / "train.previous-2").exists()
    stage_train(_cfg(store, run, "1e-3"), force=True, progress=False)  # asked: replaced, the kept run stays
    assert not (tmp_path / "train.previous-2").exists() and kept.is_dir()
    assert '"lr": 0.001' in (run / "train_config.json").read_text()
