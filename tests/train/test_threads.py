"""The trainer's thread policy: compute threads = cores left after the data workers, overridable."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointact.train import TrainConfig, apply_overrides
from pointact.train import threads as th


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_compute_threads_leaves_cores_to_workers(monkeypatch) -> None:
    monkeypatch.setattr(th, "available_cores", lambda: 8)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert th.compute_threads(num_workers=2) == 6
    assert th.compute_threads(num_workers=9) == 1  # at least one
    assert th.compute_threads(num_workers=1, processes=2) == 3  # 4 cores per process
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")
    assert th.compute_threads(num_workers=1) == 1
    assert th.compute_threads(num_workers=1, num_threads=5) == 5  # explicit wins


def test_apply_only_lowers_unless_explicit(monkeypatch, restore_threads) -> None:
    monkeypatch.setattr(th, "available_cores", lambda: 64)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    torch.set_num_threads(1)
    assert th.apply_thread_policy(num_workers=1) == 1  # the user's 1 thread stays
    assert torch.get_num_threads() == 1
    assert th.apply_thread_policy(num_workers=1, num_threads=2) == 2
    assert torch.get_num_threads() == 2
    monkeypatch.setattr(th, "available_cores", lambda: 2)
    assert th.apply_thread_policy(num_workers=1) == 1
    assert torch.get_num_threads() == 1


def test_num_threads_config_field() -> None:
    assert TrainConfig().num_threads is None
    cfg = apply_overrides(TrainConfig(), ["--num_threads=3"])
    assert cfg.num_threads == 3
    assert apply_overrides(cfg, ["--num_threads=none"]).num_threads is None
    with pytest.raises(ValueError, match="num_threads"):
        TrainConfig(num_threads=0)


class _CachedTinyDataset:
    """TinyDataset that reports a frame cache holding all of it (as ``ChunkDataset.frame_cache_holds_all``)."""

    def __init__(self, holds: bool) -> None:
        from tests.train._tiny import TinyDataset

        self.data, self.holds = TinyDataset(), holds

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, i: int) -> dict:
        return self.data[i]

    def frame_cache_holds_all(self) -> bool:
        return self.holds


def _trainer(tmp_path, holds=True, resume=False, **kw):
    from pointact.train.trainer import Trainer
    from tests.train._tiny import TinyPolicy, tiny_collate, tiny_train_config

    kw = {"num_workers": 1, "steps": 10, "ckpt_every": 5, **kw}
    cfg = tiny_train_config(tmp_path, **kw)  # 24 samples / batch 4: 6 steps a pass
    torch.manual_seed(0)
    return Trainer(cfg, resume=resume, policy=TinyPolicy(cfg.policy), dataset=_CachedTinyDataset(holds),
                   collate_fn=tiny_collate, progress=False)


def test_trainer_takes_the_worker_core_once_its_cache_is_warm(tmp_path, monkeypatch, restore_threads) -> None:
    """One worker whose cache holds the data: 1 compute thread for the first pass, then both cores; the count
    is a function of the step, so a run resumed after the switch starts on 2 threads."""
    monkeypatch.setattr(th, "available_cores", lambda: 2)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    torch.set_num_threads(2)
    trainer = _trainer(tmp_path / "a")
    cpu = trainer.cpu_tuning
    assert (cpu.threads, cpu.warm_step, cpu.warm_threads) == (1, 6, 2)
    seen = []
    for step in range(8):
        trainer.step(step)
        seen.append(torch.get_num_threads())
    assert seen == [1] * 6 + [2] * 2
    del trainer

    torch.set_num_threads(2)
    first = _trainer(tmp_path / "b")
    first.run()  # 10 steps, checkpoints at 5 and 10
    torch.set_num_threads(2)
    resumed = _trainer(tmp_path / "b", resume=True, steps=12)
    assert resumed.start_step == 10 and resumed.cpu_tuning.threads == 2 and torch.get_num_threads() == 2


@pytest.mark.parametrize("kw", [{"holds": False}, {"num_threads": 1}, {"num_workers": 2}])
def test_no_switch_without_a_warm_single_worker_cache(tmp_path, monkeypatch, restore_threads, kw) -> None:
    monkeypatch.setattr(th, "available_cores", lambda: 4)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    torch.set_num_threads(4)
    holds = kw.pop("holds", True)
    trainer = _trainer(tmp_path, holds=holds, **kw)
    cpu = trainer.cpu_tuning
    assert cpu.warm_step is None and cpu.warm_threads == cpu.threads


def test_warm_threads_keep_the_users_ceiling(monkeypatch) -> None:
    monkeypatch.setattr(th, "available_cores", lambda: 8)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert th.warm_cache_threads(initial_threads=8) == 8
    assert th.warm_cache_threads(initial_threads=3) == 3  # OMP_NUM_THREADS=3 stays the ceiling
    assert th.warm_cache_threads(initial_threads=8, processes=2) == 4


def _record_batches(model: torch.nn.Module) -> list[dict]:
    """Every batch ``model`` is called with from now on, in order."""
    seen, forward = [], model.forward
    model.forward = lambda batch: forward(seen.append(batch) or batch)
    return seen


def test_worker_hands_its_warm_cache_to_the_trainer(tmp_path, monkeypatch, restore_threads) -> None:
    """One worker on 2 cores with a real store: after the first pass the batches are built in the training
    process from the cache the worker exported, the worker stops, and the batches and losses are the ones
    the worker would have given (the model's RNG stream is untouched by the new loader)."""
    from pointact.train.cpu_tuning import CpuTuning
    from pointact.train.trainer import Trainer
    from tests.train._store import tiny_pointact_config, write_tiny_store

    monkeypatch.setattr(th, "available_cores", lambda: 2)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    store = write_tiny_store(tmp_path / "store.zarr")  # 18 frames: 5 steps a pass at batch 4

    def run(name: str, handoff: bool) -> tuple[Trainer, list[float], list[dict]]:
        torch.set_num_threads(2)
        cfg = tiny_pointact_config(store, tmp_path / name, steps=9, num_workers=1, mixed_precision="no",
                                   ckpt_every=100, vlm_cache_dir=str(tmp_path / "vlm"))
        with monkeypatch.context() as patch:
            if not handoff:  # the worker keeps building the batches from its cache (as before the handoff)
                patch.setattr(CpuTuning, "_prepare_cache_handoff", lambda self, dataset: None)
            trainer = Trainer(cfg, progress=False)
        handoff_dir = trainer.cpu_tuning.cache_handoff.parent if handoff else None
        batches = _record_batches(trainer.model)
        losses, workers = [], []
        for step in range(cfg.steps):
            trainer.step(step)
            losses.append(float(trainer.window.means(trainer.device)[1][0]))
            trainer.window.reset()
            workers.append(trainer.loader_workers)
        expected = [1] * 5 + ([0] * 4 if handoff else [1] * 4)  # from the warm step (5) on, when handed off
        assert workers == expected and trainer.cpu_tuning.warm_step == 5
        assert trainer.cpu_tuning.cache_handoff is None and (handoff_dir is None or not handoff_dir.exists())  # removed
        return trainer, losses, batches

    worker_run, worker_losses, worker_batches = run("worker", handoff=False)
    handed_run, handed_losses, handed_batches = run("handed", handoff=True)
    assert len(handed_run.dataset.frame_cache.entries) == 18  # the worker's, adopted
    assert len(worker_batches) == len(handed_batches) == 9
    for a, b in zip(worker_batches, handed_batches, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], torch.Tensor):
                assert torch.equal(a[k], b[k]), k
    np.testing.assert_allclose(handed_losses, worker_losses, rtol=1e-5)
    del worker_run, handed_run


class _DamagedExportTinyDataset(_CachedTinyDataset):
    """A warm single-worker cache whose export arrives damaged (a truncated pickle): the worker
    writes it as soon as it is asked to export, the training process adopts it with the real
    reader, :func:`pointact.data.frame_cache.load_frame_cache`."""

    def __init__(self) -> None:
        super().__init__(holds=True)
        self.export: str | None = None

    def export_frame_cache_to(self, path) -> None:
        self.export = None if path is None else str(path)

    def __getitem__(self, i: int) -> dict:
        if self.export is not None:  # once, as the real dataset writes its export
            import pickle
            from pathlib import Path

            data = pickle.dumps({"frames": np.arange(len(self)), "cache": {}, "bytes": 0})
            Path(self.export).write_bytes(data[: len(data) // 2])
            self.export = None
        return self.data[i]

    def adopt_frame_cache(self, path) -> None:
        from pointact.data.frame_cache import load_frame_cache

        load_frame_cache(path, np.arange(len(self)))


def test_a_damaged_frame_cache_export_keeps_the_worker(tmp_path, monkeypatch, restore_threads, caplog) -> None:
    """A frame cache file that does not unpickle costs the hand-off, not the run: a warning naming
    the file, the worker goes on building the batches and every step runs."""
    import logging

    from pointact.train.trainer import Trainer
    from tests.train._tiny import TinyPolicy, tiny_collate, tiny_train_config

    monkeypatch.setattr(th, "available_cores", lambda: 2)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    torch.set_num_threads(2)
    cfg = tiny_train_config(tmp_path, num_workers=1, steps=8, ckpt_every=8)
    torch.manual_seed(0)
    trainer = Trainer(cfg, policy=TinyPolicy(cfg.policy), dataset=_DamagedExportTinyDataset(),
                      collate_fn=tiny_collate, progress=False)
    assert trainer.cpu_tuning.warm_step == 6 and trainer.cpu_tuning.cache_handoff is not None
    with caplog.at_level(logging.WARNING, logger="pointact.train.cpu_tuning"):
        result = trainer.run()
    assert result.step == 8 and np.isfinite(result.metrics["train/loss"])
    assert "is not a whole frame cache (UnpicklingError" in caplog.text or "is not a whole frame cache (EOFError" in (
        caplog.text), caplog.text
    assert "the data worker keeps building the batches" in caplog.text
