"""Same-machine reproducibility of a demo-config training: two real ``pointact train metaworld_demo``
runs log the same loss at every step, bit for bit, through the two-thread phase (one data worker
until its frame cache holds every frame, then the trainer computes on both cores).

Across CPU types this does not hold: their kernels round differently, so losses part where the
thread count changes and a 120-episode evaluation moves by a few episodes per task."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from pointact.train.threads import available_cores
from tests.cli.conftest import cli_argv, cli_env
from tests.conftest import REPO_ROOT

STEPS = 14  # the tiny store's 18 frames at batch 2: one pass is 9 steps, the switch comes at step 9


def _train(store: Path, out: Path) -> tuple[list[float], str]:
    argv = cli_argv(
        "train", "metaworld_demo", f"--data.root={store}", f"--output_dir={out}", f"--steps={STEPS}",
        "--schedule.warmup_steps=2", "--global_batch_size=2", "--policy.point_cloud.max_points=64",
        "--logger=none", "--num_workers=1", "--log_every=1", f"--ckpt_every={STEPS}", "--cpu", "--no-progress",
        *[f"--policy.point_cloud.workspace_{m}={v}" for m, v in (("min", "-1,-1,-1"), ("max", "1,1,1"))],
    )  # fmt: skip
    env = cli_env()
    env.pop("OMP_NUM_THREADS")  # the trainer's own thread policy, as a user runs it
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, env=env, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [row["train/loss"] for row in rows if "train/loss" in row]
    return losses, proc.stderr


@pytest.mark.skipif(available_cores() < 2, reason="the two-thread phase needs two cores")
def test_two_demo_config_trainings_log_equal_losses_bit_for_bit(tmp_path):
    from tests.train._store import write_tiny_store

    store = write_tiny_store(tmp_path / "mw.zarr", cams=("corner4", "corner"), gripper_action=True)
    first, log = _train(store, tmp_path / "a")
    second, _ = _train(store, tmp_path / "b")
    assert len(first) == STEPS
    assert "1 -> 2 torch compute threads" in log, log[-3000:]  # the two-thread phase ran
    assert first == second, [(k + 1, a, b) for k, (a, b) in enumerate(zip(first, second)) if a != b]
