"""Logged metrics: per-term losses, lr, samples/s to metrics.jsonl and TensorBoard; W&B only when asked."""

from __future__ import annotations

import importlib.util
import json

import pytest
import torch

from pointact.train.loggers import make_logger
from pointact.train.trainer import train
from tests.train._tiny import TinyDataset, TinyPolicy, tiny_collate, tiny_train_config


def test_metrics_jsonl_and_tensorboard(tmp_path):
    cfg = tiny_train_config(tmp_path, steps=4, log_every=2, logger="tensorboard")
    torch.manual_seed(0)
    train(cfg, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4]
    for row in rows:
        assert {"train/loss", "train/l1", "train/l2", "train/lr", "train/grad_norm", "perf/samples_per_s"} <= set(row)
        assert row["train/loss"] == pytest.approx(row["train/l2"])  # the tiny policy's loss is its L2 term
    assert rows[0]["train/lr"] == pytest.approx(5e-5)  # end of the 2-step warm-up
    events = list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None, reason="wandb is installed")
def test_wandb_missing_names_the_extra(tmp_path):
    with pytest.raises(ImportError, match=r"pip install 'pointact\[wandb\]'"):
        make_logger("wandb", tmp_path, name="x", config={}, project="p")
