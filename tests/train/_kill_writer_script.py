"""Run by test_resume_kill.py: trains the tiny policy like ``kill_config`` and blocks in one phase of
writing checkpoint ``step_00000006`` (after writing ``MARKER``), so that the test can SIGKILL it there.

Usage: ``_kill_writer_script.py RUN_DIR PHASE MARKER`` with PHASE one of
``model`` (``model.safetensors`` half written), ``fsync`` (temporary directory complete, not yet
renamed), ``link`` (renamed to ``step_00000006``, ``last`` not yet switched).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.train._tiny import TinyDataset, TinyPolicy, kill_config, tiny_collate

TARGET = "step_00000006"


def main() -> None:
    run_dir, phase, marker = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
    from pointact.train import checkpoint, trainer

    def block() -> None:
        marker.write_text(str(os.getpid()))
        time.sleep(600)

    class BlockingPolicy(TinyPolicy):
        def save_pretrained(self, path):
            super().save_pretrained(path)
            if phase == "model" and Path(path).name.endswith(TARGET):
                weights = Path(path) / "model.safetensors"
                data = weights.read_bytes()
                weights.write_bytes(data[: len(data) // 2])
                block()

    if phase == "fsync":
        fsync_file = checkpoint._fsync_file

        def blocking_fsync(path):
            if TARGET in str(path):
                block()
            fsync_file(path)

        checkpoint._fsync_file = blocking_fsync
    elif phase == "link":
        point_link = trainer.point_link

        def blocking_link(root, name, target):
            if target.name == TARGET:
                block()
            point_link(root, name, target)

        trainer.point_link = blocking_link
    cfg = kill_config(run_dir)
    torch.manual_seed(123)
    trainer.train(cfg, policy=BlockingPolicy(cfg.policy), dataset=TinyDataset(), collate_fn=tiny_collate,
                  progress=False)
    sys.exit("the run finished without reaching the blocking phase")


if __name__ == "__main__":
    main()
