"""Preemption as a cluster scheduler does it: SIGTERM to the whole process group of a real
``pointact train``, DataLoader workers included. The run writes its checkpoint at the step it
stopped, exits 143 (128 + SIGTERM) and ``--resume`` ends where an uninterrupted run ends."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch

from pointact.train.checkpoint import load_training_state
from tests.cli.conftest import cli_argv, cli_env
from tests.conftest import REPO_ROOT

STEPS = 14
CKPT_EVERY = 4  # periodic checkpoints at 4, 8, 12: the kill lands between them


def _common(store: Path, out: Path, workers: int) -> list[str]:
    return [
        f"--data.root={store}", "--schedule.decay=constant", "--schedule.warmup_steps=0", "--global_batch_size=2",
        "--policy.point_cloud.max_points=64", "--logger=none", f"--num_workers={workers}", "--log_every=1",
        f"--ckpt_every={CKPT_EVERY}", "--cpu", "--num_threads=1", f"--output_dir={out}", "--no-progress",
        *[f"--policy.point_cloud.workspace_{m}={v}" for m, v in (("min", "-1,-1,-1"), ("max", "1,1,1"))],
    ]  # fmt: skip


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    from tests.train._store import write_tiny_store

    return write_tiny_store(tmp_path_factory.mktemp("store") / "mw.zarr", cams=("corner4", "corner"),
                            gripper_action=True)


@pytest.fixture(scope="module")
def uninterrupted(store, tmp_path_factory) -> dict[str, torch.Tensor]:
    from pointact.policy import load_policy

    out = tmp_path_factory.mktemp("full")
    proc = subprocess.run(cli_argv("train", "metaworld_demo", *_common(store, out, 0), f"--steps={STEPS}"),
                          capture_output=True, text=True, timeout=600, env=cli_env(), cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return load_policy(out / "checkpoints/last").state_dict()


def _train_until_killed(argv: list[str], kill_after_step: int) -> tuple[int, str]:
    """Start ``argv`` as its own process group, SIGTERM the group once step ``kill_after_step`` is
    logged; (exit status, log)."""
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=cli_env(),
                            cwd=REPO_ROOT, start_new_session=True)
    lines: list[str] = []
    reached = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)
            if f" step {kill_after_step}/{STEPS}" in line:
                reached.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert reached.wait(300), "".join(lines)[-3000:]
        os.killpg(proc.pid, signal.SIGTERM)  # the trainer and its DataLoader workers, as SLURM sends it
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    reader.join(10)
    return code, "".join(lines)


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_process_group_sigterm_checkpoints_exits_143_and_resumes_exactly(store, uninterrupted, tmp_path, workers):
    from pointact.policy import load_policy

    out = tmp_path / "run"
    argv = cli_argv("train", "metaworld_demo", *_common(store, out, workers), f"--steps={STEPS}")
    code, log = _train_until_killed(argv, kill_after_step=5)
    assert code == 143, f"exit {code}:\n{log[-3000:]}"
    assert "Traceback" not in log and "killed by signal" not in log, log[-3000:]
    last = out / "checkpoints" / "last"
    stopped = int(load_training_state(last).state["step"])
    assert CKPT_EVERY < stopped < STEPS, f"`last` is step {stopped}: the steps since the periodic checkpoint are lost"
    assert f"stopped by a signal after step {stopped}" in log

    resumed = subprocess.run([*argv, "--resume"], capture_output=True, text=True, timeout=600, env=cli_env(),
                             cwd=REPO_ROOT)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert int(load_training_state(last).state["step"]) == STEPS
    got = load_policy(last).state_dict()
    for key, want in uninterrupted.items():
        torch.testing.assert_close(got[key], want, rtol=0, atol=0, msg=f"{key} differs from the uninterrupted run")


_HOLD_AND_FAIL = """
import sys, torch
from pathlib import Path
from pointact.train.trainer import Trainer
from tests.train._tiny import TinyDataset, TinyPolicy, tiny_collate, tiny_train_config
cfg = tiny_train_config(Path(sys.argv[1]), num_workers=2, steps=4)
TRAINER = Trainer(cfg, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate, progress=False)
TRAINER.step(0)  # the workers are up and busy; the trainer stays referenced until the interpreter exits
raise SystemExit(3)
"""


def test_a_process_that_exits_with_its_data_workers_alive_still_exits(tmp_path):
    """The workers outlive a group SIGTERM, not their process's own exit: multiprocessing's exit
    handler still ends them (it would wait for them forever if they ignored its SIGTERM)."""
    env = {**cli_env(), "PYTHONPATH": f"{cli_env()['PYTHONPATH']}{os.pathsep}{REPO_ROOT}"}
    proc = subprocess.run([sys.executable, "-c", _HOLD_AND_FAIL, str(tmp_path / "run")], capture_output=True,
                          text=True, timeout=120, env=env, cwd=REPO_ROOT)
    assert proc.returncode == 3, proc.stderr[-3000:]
