"""2-process gloo DDP on CPU gives the same weights as 1 process with the same global batch."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pointact.train.trainer import train
from tests.train._tiny import (
    TinyDataset,
    TinyPolicy,
    absolute_pythonpath,
    ddp_train_config,
    state_dict_of,
    tiny_collate,
)

SCRIPT = Path(__file__).with_name("_ddp_script.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(out_dir: Path, num_processes: int, grad_accum: int, store: Path | None = None) -> dict:
    cmd = [
        sys.executable, "-m", "accelerate.commands.launch",
        "--multi_gpu", "--num_processes", str(num_processes), "--num_machines", "1",
        "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(_free_port()),
        str(SCRIPT), str(out_dir), str(grad_accum), *([str(store)] if store else []),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": absolute_pythonpath()}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=480, env=env, cwd=out_dir.parent)
    assert proc.returncode == 0, f"accelerate launch failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    info = torch.load(out_dir / "info.pt")
    assert info["world"] == num_processes, "the launcher did not start a process group"
    return {"weights": torch.load(out_dir / "weights.pt"), **info}


@pytest.mark.parametrize("grad_accum", [pytest.param(1, marks=pytest.mark.slow), 2])
def test_two_process_gloo_ddp_matches_single_process(tmp_path, grad_accum):
    cfg = ddp_train_config(tmp_path / "single", 1)
    torch.manual_seed(0)
    single = train(cfg, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(pad_every=0), collate_fn=tiny_collate)
    ref = state_dict_of(single.policy)

    ddp = _launch(tmp_path / "ddp", 2, grad_accum)
    torch.manual_seed(0)
    init = state_dict_of(TinyPolicy(cfg.policy))
    for key, value in ref.items():
        torch.testing.assert_close(ddp["weights"][key], value, rtol=0, atol=1e-5, msg=f"{key} differs under DDP")
    assert max((ref[k] - init[k]).abs().max() for k in ref) > 1e-2  # training moved the weights
    assert ddp["metrics"]["train/loss"] == pytest.approx(single.metrics["train/loss"], rel=1e-5)


@pytest.mark.slow
def test_two_process_ddp_real_pointact_matches_single_process(tmp_path):
    """Real tiny PointACT (its regression head leaves parameters unused: find_unused_parameters)."""
    from tests.train._store import tiny_pointact_config, write_tiny_store
    from tests.train._tiny import pointact_ddp_overrides

    store = write_tiny_store(tmp_path / "store.zarr")
    single = train(tiny_pointact_config(store, tmp_path / "single", **pointact_ddp_overrides(1)))
    ref = {k: v.detach().clone() for k, v in single.policy.state_dict().items()}
    ddp = _launch(tmp_path / "ddp", 2, 1, store)
    # Attention key biases get (mathematically) zero gradient, i.e. float noise that Adam normalises to
    # lr-sized steps: ~3e-5 apart after 2 steps at lr 1e-3; every other weight agrees to ~1e-7.
    for key, value in ref.items():
        torch.testing.assert_close(ddp["weights"][key], value, rtol=0, atol=1e-4, msg=f"{key} differs under DDP")
    # (no train/loss comparison: with padded chunks the logged loss is the mean of per-process means, which
    # differs from one process's mean; the gradient does not, see test_ddp_gradients.py and train/README.md)
