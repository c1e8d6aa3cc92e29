"""Deterministic, resumable data order: the batch at step ``s`` is a function of (seed, s) only.

The training stream is an endless sequence of *global positions* ``pos = 0, 1, 2, ...``;
position ``pos`` reads dataset index ``perm_e[pos % N]`` where ``e = pos // N`` is the epoch
and ``perm_e`` a permutation seeded by ``(seed, e)``. Optimiser step ``s`` consumes positions
``[s·G, (s+1)·G)`` (``G`` = global batch); process ``r`` of ``W`` takes the contiguous block
``[s·G + r·G/W, s·G + (r+1)·G/W)``, split further into gradient-accumulation micro-batches.
So the samples of a step do not depend on the number of processes, and a resumed run
restarts at position ``s·G`` and sees exactly the batches the uninterrupted run would have.

:class:`PositionSeededDataset` seeds python / numpy / torch random generators from
``(seed, pos)`` around each ``__getitem__`` (and calls ``set_epoch(pos // N)`` on datasets that
seed their own per-sample generators by epoch), so random augmentations are reproducible too,
whatever the number of data-loader workers (the caller's generator states are restored).
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler


def epoch_permutation(num_samples: int, seed: int, epoch: int) -> np.ndarray:
    """The dataset order of ``epoch``: int64 ``(num_samples,)``."""
    return np.random.default_rng([seed, epoch, 0x5EED]).permutation(num_samples)


class GlobalBatchSampler(Sampler[list[tuple[int, int]]]):
    """Endless batch sampler yielding this process's micro-batches as ``[(pos, index), ...]``.

    Args:
        num_samples: dataset length ``N``.
        global_batch_size: samples per optimiser step over all processes ``G``.
        world_size / rank: process group layout.
        grad_accum_steps: micro-batches per optimiser step and process.
        seed: data-order seed.
        start_step: first optimiser step to produce (resume point).
    """

    def __init__(
        self,
        num_samples: int,
        global_batch_size: int,
        *,
        world_size: int = 1,
        rank: int = 0,
        grad_accum_steps: int = 1,
        seed: int = 0,
        start_step: int = 0,
    ):
        if num_samples < 1:
            raise ValueError("the training dataset is empty; check data.root and that episodes were written")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is outside world_size {world_size}")
        denom = world_size * grad_accum_steps
        if global_batch_size % denom:
            raise ValueError(
                f"global batch {global_batch_size} is not divisible by world_size x grad_accum_steps = {denom}"
            )
        if start_step < 0:
            raise ValueError(f"start_step must be >= 0, got {start_step}")
        self.num_samples = num_samples
        self.global_batch_size = global_batch_size
        self.world_size, self.rank = world_size, rank
        self.grad_accum_steps = grad_accum_steps
        self.micro_batch_size = global_batch_size // denom
        self.seed = seed
        self.start_step = start_step
        self._perm_cache: dict[int, np.ndarray] = {}

    def index_at(self, positions: np.ndarray) -> np.ndarray:
        """Dataset indices of global ``positions`` (int64 array)."""
        epochs = positions // self.num_samples
        out = np.empty_like(positions)
        for epoch in np.unique(epochs):  # at most two epochs per micro-batch
            sel = epochs == epoch
            out[sel] = self._perm(int(epoch))[positions[sel] % self.num_samples]
        return out

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perm_cache:
            if len(self._perm_cache) >= 2:
                self._perm_cache.pop(min(self._perm_cache))
            self._perm_cache[epoch] = epoch_permutation(self.num_samples, self.seed, epoch)
        return self._perm_cache[epoch]

    def positions(self, step: int, micro: int) -> np.ndarray:
        """Global positions of micro-batch ``micro`` of optimiser step ``step`` on this process."""
        per_process = self.global_batch_size // self.world_size
        start = step * self.global_batch_size + self.rank * per_process + micro * self.micro_batch_size
        return np.arange(start, start + self.micro_batch_size, dtype=np.int64)

    def data_position(self, step: int) -> dict[str, int]:
        """Where the stream stands before optimiser step ``step``: epoch, index within it, samples seen."""
        seen = step * self.global_batch_size
        return {"epoch": seen // self.num_samples, "index": seen % self.num_samples, "samples_seen": seen}

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        step = self.start_step
        while True:
            for micro in range(self.grad_accum_steps):
                pos = self.positions(step, micro)
                yield list(zip(pos.tolist(), self.index_at(pos).tolist()))
            step += 1

    def __len__(self) -> int:  # endless; DataLoader only needs this for len(loader)
        return 2**62


def _sample_seed(seed: int, pos: int) -> int:
    return int(np.random.SeedSequence([seed, pos, 0xA06]).generate_state(1, dtype=np.uint32)[0])


class PositionSeededDataset(Dataset):
    """Wraps a map-style dataset: item ``(pos, index)`` is ``dataset[index]`` drawn with RNGs seeded by ``(seed, pos)``."""

    def __init__(self, dataset: Any, seed: int):
        self.dataset = dataset
        self.seed = seed

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item: tuple[int, int]) -> Any:
        pos, index = item
        sample_seed = _sample_seed(self.seed, pos)
        py_state, np_state = random.getstate(), np.random.get_state()
        with torch.random.fork_rng(devices=[]):
            random.seed(sample_seed)
            np.random.seed(sample_seed)
            torch.default_generator.manual_seed(sample_seed)  # the CPU one fork_rng restores (manual_seed also
            # seeds every accelerator's and, before CUDA starts, queues that with a formatted stack: ~70 us a sample)
            if hasattr(self.dataset, "set_epoch"):  # datasets with their own (seed, epoch, index) RNG
                self.dataset.set_epoch(pos // len(self.dataset))
            try:
                return self.dataset[index]
            finally:
                random.setstate(py_state)
                np.random.set_state(np_state)
