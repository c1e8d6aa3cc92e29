"""The trainer's thread policy: compute threads = cores left after the data workers, overridable."""

from __future__ import annotations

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
