"""DDP at the gradient level, and resume onto another number of processes.

The rule (``trainer._loss_weights``): an optimiser step's gradient is that of ONE mean of the loss over
every valid (unpadded) chunk step of the global batch, whatever the split into processes and
accumulation micro-batches; each process draws its model randomness (dropout) from its own stream
seeded ``seed * 1000 + rank`` (``+ 7919 * start_step`` after a resume onto another process count).
Compared here: the gradients the optimiser sees (no clipping, so nothing rescales them), with padded
chunks, dropout off and on, accumulation 1 and 2, 1 process and 2 gloo processes, against a
reference computed from that rule by hand.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pointact.train.sampler import PositionSeededDataset, epoch_permutation
from pointact.train.trainer import train
from tests.train._tiny import (
    GRAD_CASES,
    RecordingDataset,
    TinyDataset,
    TinyPolicy,
    absolute_pythonpath,
    grad_train_config,
    state_dict_of,
    tiny_collate,
    train_recording_gradients,
)

SCRIPT = Path(__file__).with_name("_ddp_grad_script.py")
G = 12  # grad_train_config's global batch


def _split_batches(cfg, world: int) -> list[list[dict]]:
    """Step 0's micro-batches per rank, by the documented data rule: rank r, micro m reads positions
    ``r·G/W + m·G/(W·accum) + [0, G/(W·accum))`` of permutation 0."""
    ds = PositionSeededDataset(TinyDataset(pad_every=3), cfg.seed)
    perm = epoch_permutation(len(ds), cfg.seed, 0)
    micro = G // (world * cfg.grad_accum_steps)
    out = []
    for r in range(world):
        starts = [r * G // world + m * micro for m in range(cfg.grad_accum_steps)]
        out.append([tiny_collate([ds[(p, int(perm[p]))] for p in range(s, s + micro)]) for s in starts])
    return out


def reference_gradients(cfg, world: int, *, weighted: bool = True) -> dict[str, torch.Tensor]:
    """The rule by hand: sum over ranks and micro-batches of (valid steps / global valid steps) x the gradient
    of each micro-batch's mean loss, rank r's dropout drawn from ``manual_seed(seed * 1000 + r)``.
    ``weighted=False``: the naive mean of the micro-batch means (what DDP + ``loss / accum`` would give)."""
    torch.manual_seed(0)
    policy = TinyPolicy(cfg.policy).train()
    batches = _split_batches(cfg, world)
    total = sum(float((~b["action_is_pad"]).sum()) for rank in batches for b in rank)
    n_micro = world * cfg.grad_accum_steps
    for r, rank_batches in enumerate(batches):
        torch.manual_seed(cfg.seed * 1000 + r)
        for b in rank_batches:
            loss, _ = policy(b)
            weight = float((~b["action_is_pad"]).sum()) / total if weighted else 1.0 / n_micro
            (loss * weight).backward()
    return {n: p.grad.detach().clone() for n, p in policy.named_parameters()}


def _assert_grads_close(got: dict, want: dict, msg: str) -> None:
    assert got.keys() == want.keys()
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=1e-5, atol=1e-6, msg=f"{msg}: gradient of {key}")


def test_the_padded_data_makes_the_weighting_matter(tmp_path):
    """Guard: on this data the naive mean of micro-batch means is measurably another gradient."""
    cfg = grad_train_config(tmp_path, grad_accum_steps=2)
    good, naive = reference_gradients(cfg, 2), reference_gradients(cfg, 2, weighted=False)
    rel = max(float((good[k] - naive[k]).norm() / good[k].norm()) for k in good)
    assert rel > 1e-2, rel
    # and dropout changes the gradient (so "dropout on" is a different case)
    dropped = reference_gradients(grad_train_config(tmp_path, grad_accum_steps=2, dropout=0.3), 2)
    assert max(float((good[k] - dropped[k]).abs().max()) for k in good) > 1e-3


@pytest.mark.parametrize(("accum", "dropout"), GRAD_CASES)
def test_single_process_gradient_is_the_global_valid_step_mean(tmp_path, accum, dropout):
    cfg = grad_train_config(tmp_path, grad_accum_steps=accum, dropout=dropout)
    _, steps = train_recording_gradients(cfg)
    _assert_grads_close(steps[0], reference_gradients(cfg, 1), f"1 process, accum {accum}, dropout {dropout}")
    if dropout == 0.0:  # without model randomness the split does not matter at all
        _assert_grads_close(steps[0], reference_gradients(grad_train_config(tmp_path), 1), "accum 2 vs 1")


# ------------------------------------------------------------------ 2 gloo processes (one launch)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ddp(tmp_path_factory):
    """One ``accelerate launch`` of 2 processes running every DDP case of this module (see the script)."""
    root = tmp_path_factory.mktemp("ddp")
    # the 1-process half of the 1 -> 2 resume: steps 0-1 written by 1 process
    torch.manual_seed(0)
    cfg = grad_train_config(root / "split_1", steps=2)
    train(cfg, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(pad_every=3), collate_fn=tiny_collate,
          progress=False)
    out = root / "out"
    out.mkdir()
    cmd = [
        sys.executable, "-m", "accelerate.commands.launch",
        "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
        "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(_free_port()),
        str(SCRIPT), str(out), str(root / "split_1"),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": absolute_pythonpath()}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=480, env=env, cwd=root)
    assert proc.returncode == 0, f"accelerate launch failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert torch.load(out / "info.pt")["world"] == 2, "the launcher did not start a process group"
    return out


@pytest.mark.parametrize(("accum", "dropout"), GRAD_CASES)
def test_two_process_gradient_is_the_global_valid_step_mean(ddp, tmp_path, accum, dropout):
    got = torch.load(ddp / "grads.pt")[(accum, dropout)]
    cfg = grad_train_config(tmp_path, grad_accum_steps=accum, dropout=dropout)
    _assert_grads_close(got, reference_gradients(cfg, 2), f"2 processes, accum {accum}, dropout {dropout}")
    if dropout == 0.0:  # = what one process with the whole batch computes
        _, single = train_recording_gradients(grad_train_config(tmp_path / "single"))
        _assert_grads_close(got, single[0], "2 processes vs 1")


def _full_run(tmp_path: Path):
    """The uninterrupted 4-step, 1-process run both resumes must reproduce (no dropout: see the module doc)."""
    ds = RecordingDataset(pad_every=3)
    torch.manual_seed(0)
    cfg = grad_train_config(tmp_path / "full", steps=4)
    full = train(cfg, policy=TinyPolicy(cfg.policy), dataset=ds, collate_fn=tiny_collate, progress=False)
    return state_dict_of(full.policy), ds.seen


def _global_order(per_rank: list[list[int]], world: int) -> list[int]:
    """Interleave per-rank served indices back into global positions: each step, rank 0's G/W then rank 1's."""
    per = G // world
    steps = len(per_rank[0]) // per
    return [i for s in range(steps) for r in range(world) for i in per_rank[r][s * per : (s + 1) * per]]


def _assert_same_weights(got: dict, want: dict, init_seed: int = 0) -> None:
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=0, atol=1e-5, msg=f"weight {key}")
    torch.manual_seed(init_seed)
    init = state_dict_of(TinyPolicy(grad_train_config(Path(".")).policy))
    assert max(float((want[k] - init[k]).abs().max()) for k in want) > 1e-2, "training moved no weight"


def test_resume_from_two_processes_onto_one(ddp, tmp_path, caplog):
    want, full_seen = _full_run(tmp_path)
    split_seen = [torch.load(ddp / f"seen_split_2_rank{r}.pt") for r in range(2)]
    assert _global_order(split_seen, 2) == full_seen[: 2 * G], "2 processes read another data order"
    ds = RecordingDataset(pad_every=3)
    torch.manual_seed(0)
    cfg = grad_train_config(ddp / "split_2", steps=4)
    with caplog.at_level("WARNING", logger="pointact.train.trainer"):
        resumed = train(cfg, resume=True, policy=TinyPolicy(cfg.policy), dataset=ds, collate_fn=tiny_collate,
                        progress=False)
    assert "written by 2 processes, resuming on 1" in caplog.text
    assert resumed.step == 4
    assert ds.seen == full_seen[2 * G :], "the resumed run did not continue at sample position 2·G"
    _assert_same_weights(state_dict_of(resumed.policy), want)


def test_resume_from_one_process_onto_two(ddp, tmp_path):
    want, full_seen = _full_run(tmp_path)
    resumed_seen = [torch.load(ddp / f"seen_resume_2_rank{r}.pt") for r in range(2)]
    assert _global_order(resumed_seen, 2) == full_seen[2 * G :]
    _assert_same_weights(torch.load(ddp / "resume_2_weights.pt"), want)
    np.testing.assert_equal(sorted(resumed_seen[0] + resumed_seen[1]), sorted(full_seen[2 * G :]))
