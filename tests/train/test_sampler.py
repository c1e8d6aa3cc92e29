"""The data order is a function of (seed, step): independent of process count, accumulation and resume."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from pointact.train.sampler import GlobalBatchSampler, PositionSeededDataset
from tests.train._tiny import TinyDataset, tiny_collate


def _steps(num_samples, global_bs, steps, world=1, accum=1, seed=0, start=0):
    """Per step, the multiset of dataset indices drawn over all processes (sorted)."""
    samplers = [
        iter(GlobalBatchSampler(num_samples, global_bs, world_size=world, rank=r, grad_accum_steps=accum, seed=seed,
                                start_step=start))
        for r in range(world)
    ]  # fmt: skip
    out = []
    for _ in range(steps):
        idx = [i for s in samplers for _ in range(accum) for _, i in next(s)]
        out.append(sorted(idx))
    return out


def test_global_batches_do_not_depend_on_world_size_or_accumulation():
    ref = _steps(10, 4, 7)
    assert _steps(10, 4, 7, world=2) == ref
    assert _steps(10, 4, 7, world=2, accum=2) == ref
    assert _steps(10, 4, 7, world=4) == ref
    assert _steps(10, 4, 7, seed=1) != ref


def test_each_epoch_is_a_permutation_and_epochs_differ():
    flat = [i for step in _steps(10, 5, 4) for i in step]
    np.testing.assert_array_equal(sorted(flat[:10]), np.arange(10))
    np.testing.assert_array_equal(sorted(flat[10:]), np.arange(10))
    s = GlobalBatchSampler(10, 5)
    assert not np.array_equal(s.index_at(np.arange(10)), s.index_at(np.arange(10, 20)))


def test_resume_at_step_continues_the_same_stream():
    full = _steps(7, 3, 9, world=1)
    assert _steps(7, 3, 4, start=5) == full[5:]
    s = GlobalBatchSampler(7, 3)
    assert s.data_position(5) == {"epoch": 2, "index": 1, "samples_seen": 15}


def test_processes_get_disjoint_slices():
    a = next(iter(GlobalBatchSampler(100, 8, world_size=2, rank=0)))
    b = next(iter(GlobalBatchSampler(100, 8, world_size=2, rank=1)))
    assert len(a) == len(b) == 4
    assert not {p for p, _ in a} & {p for p, _ in b}


def test_bad_layouts_are_rejected():
    with pytest.raises(ValueError, match="not divisible"):
        GlobalBatchSampler(10, 6, world_size=4)
    with pytest.raises(ValueError, match="empty"):
        GlobalBatchSampler(0, 4)


def test_augmentation_is_reproducible_across_worker_counts_and_leaves_caller_rng_alone():
    ds = PositionSeededDataset(TinyDataset(), seed=3)

    def batches(workers):
        sampler = GlobalBatchSampler(len(ds), 4, seed=3)
        loader = DataLoader(ds, batch_sampler=sampler, collate_fn=tiny_collate, num_workers=workers)
        return [b["feat"] for b in itertools.islice(iter(loader), 3)]

    torch.manual_seed(0)
    np.random.seed(0)
    expected_torch, expected_np = torch.rand(1), np.random.rand()
    torch.manual_seed(0)
    np.random.seed(0)
    ds[(3, 3)]
    assert torch.rand(1) == expected_torch and np.random.rand() == expected_np  # caller RNG untouched
    b0, b2 = batches(0), batches(2)
    for x, y in zip(b0, b2):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    # the jitter really is random per position: the same index at another position differs
    assert not torch.equal(torch.from_numpy(ds[(0, 5)]["points"]),
                           torch.from_numpy(ds[(24, 5)]["points"]))
