"""The CPU facts the precision choices rest on, checked against the kernel's own report, and the
trainer naming its precision and the CPU in its log."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch

from pointact.cpu import cpu_capability, cpu_has_fast_bf16, cpu_model, describe_cpu

CPUINFO = Path("/proc/cpuinfo")


@pytest.mark.skipif(not CPUINFO.is_file(), reason="needs Linux's /proc/cpuinfo")
def test_bf16_support_agrees_with_the_kernels_cpu_flags():
    text = CPUINFO.read_text()
    flags = next(line for line in text.splitlines() if line.startswith("flags")).split()
    assert cpu_has_fast_bf16() == ("amx_bf16" in flags or "avx512_bf16" in flags), flags
    assert cpu_model() in text
    assert cpu_capability() == torch.backends.cpu.get_cpu_capability()
    assert describe_cpu() == f"{cpu_model()} ({cpu_capability()}, bf16 {'in hardware' if cpu_has_fast_bf16() else 'emulated'})"


@pytest.mark.parametrize("mixed_precision", ["bf16", "no"])
def test_the_trainer_logs_its_precision_and_the_cpu(tmp_path, caplog, mixed_precision):
    from pointact.train.trainer import Trainer
    from tests.train._tiny import TinyDataset, TinyPolicy, tiny_collate, tiny_train_config

    cfg = tiny_train_config(tmp_path, mixed_precision=mixed_precision)
    with caplog.at_level(logging.INFO, logger="pointact.train.trainer"):
        Trainer(cfg, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate, progress=False)
    records = [r for r in caplog.records if "on " + describe_cpu() in r.getMessage()]
    assert len(records) == 1, caplog.text
    message, level = records[0].getMessage(), records[0].levelno
    if mixed_precision == "no":
        assert message.startswith("training in float32") and level == logging.INFO
    elif cpu_has_fast_bf16():
        assert message.startswith("training under bf16 autocast") and level == logging.INFO
    else:
        assert "emulated here" in message and "--mixed_precision=no" in message and level == logging.WARNING
