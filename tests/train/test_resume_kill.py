"""Resume under harder conditions: 2 DataLoader workers, and a real training process SIGKILLed while it
writes a checkpoint (the previous checkpoint stays loadable and ``resume`` reproduces the uninterrupted run)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from pointact.train.checkpoint import list_checkpoints, load_training_state
from pointact.train.trainer import train
from tests.conftest import REPO_ROOT
from tests.train._tiny import (
    TinyDataset,
    TinyPolicy,
    absolute_pythonpath,
    kill_config,
    state_dict_of,
    tiny_collate,
)

SCRIPT = Path(__file__).with_name("_kill_writer_script.py")


class SimulatedCrash(RuntimeError):
    pass


def _run(cfg, *, resume=False, eval_fn=None):
    torch.manual_seed(123)
    return train(cfg, resume=resume, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate,
                 eval_fn=eval_fn, progress=False)


def _assert_same_weights(got, want):
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=0, atol=1e-6, msg=f"weight {key} differs after resume")
    torch.manual_seed(123)
    init = state_dict_of(TinyPolicy(kill_config(Path(".")).policy))
    assert max(float((want[k] - init[k]).abs().max()) for k in want) > 1e-2, "training moved no weight"


def test_resume_with_two_dataloader_workers_matches_an_uninterrupted_run_without(tmp_path):
    """The data order and augmentation are functions of (seed, position): 2 worker processes (before and after
    the interruption) change nothing."""
    full = _run(kill_config(tmp_path / "full", eval_every=1), eval_fn=lambda p, s: {"s": float(s)})

    def crash_at_5(policy, step):
        if step == 5:
            raise SimulatedCrash("simulated crash at step 5")
        return {"s": float(step)}

    cfg = kill_config(tmp_path / "split", num_workers=2, eval_every=1)
    with pytest.raises(SimulatedCrash):
        _run(cfg, eval_fn=crash_at_5)  # checkpoint at 3; steps 4-5 lost
    assert (tmp_path / "split/checkpoints/last").resolve().name == "step_00000003"
    resumed = _run(cfg, resume=True, eval_fn=lambda p, s: {"s": float(s)})
    assert resumed.step == 6
    _assert_same_weights(state_dict_of(resumed.policy), state_dict_of(full.policy))


@pytest.mark.parametrize("phase", ["model", "fsync", "link"])
def test_sigkill_while_writing_a_checkpoint_keeps_the_previous_one_and_resume_works(tmp_path, phase):
    run_dir, marker = tmp_path / "run", tmp_path / "blocked"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": absolute_pythonpath()}
    proc = subprocess.Popen([sys.executable, str(SCRIPT), str(run_dir), phase, str(marker)], cwd=REPO_ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert marker.exists(), f"the writer never reached phase {phase!r}:\n{proc.communicate(timeout=10)[0][-3000:]}"
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    ckpts = run_dir / "checkpoints"
    leftovers = sorted(p.name for p in ckpts.iterdir() if p.name.startswith(".tmp-"))
    if phase in ("model", "fsync"):  # killed mid-write: the unfinished step 6 is only a temporary directory
        assert leftovers == [".tmp-step_00000006"], leftovers
        assert [p.name for p in list_checkpoints(ckpts)] == ["step_00000003"]
    else:  # killed between the rename and the link switch: step 6 is complete, `last` still names step 3
        assert [p.name for p in list_checkpoints(ckpts)] == ["step_00000003", "step_00000006"]
    last = ckpts / "last"
    assert last.resolve().name == "step_00000003"
    # the previous checkpoint is whole: its manifest verifies and it loads as a policy
    assert load_training_state(last).state["step"] == 3
    TinyPolicy.from_pretrained(last)

    cfg = kill_config(run_dir)
    resumed = _run(cfg, resume=True)
    assert resumed.step == 6 and last.resolve().name == "step_00000006"
    assert not [p for p in ckpts.iterdir() if p.name.startswith(".tmp-")], "stale temporary files were kept"
    full = _run(kill_config(tmp_path / "full"))
    _assert_same_weights(state_dict_of(resumed.policy), state_dict_of(full.policy))
    _assert_same_weights(state_dict_of(TinyPolicy.from_pretrained(last)), state_dict_of(full.policy))
