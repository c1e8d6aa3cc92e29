"""Run by test_ddp.py under ``accelerate launch --multi_gpu --num_processes N``: trains the tiny policy on CPU.

Usage: ``_ddp_script.py OUT_DIR GRAD_ACCUM_STEPS [STORE]``; with ``STORE`` the real tiny PointACT is
trained on that episode store instead. The main process writes ``OUT_DIR/weights.pt`` (final
state dict) and ``OUT_DIR/info.pt`` (world size, last metrics).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.train._tiny import TinyDataset, TinyPolicy, ddp_train_config, pointact_ddp_overrides, tiny_collate


def main() -> None:
    out_dir, grad_accum = Path(sys.argv[1]), int(sys.argv[2])
    from accelerate import PartialState

    from pointact.train.trainer import train

    if len(sys.argv) > 3:
        from tests.train._store import tiny_pointact_config

        cfg = tiny_pointact_config(Path(sys.argv[3]), out_dir / "run", **pointact_ddp_overrides(grad_accum))
        result = train(cfg)
    else:
        cfg = ddp_train_config(out_dir / "run", grad_accum)
        torch.manual_seed(0)
        result = train(cfg, policy=TinyPolicy(cfg.policy), dataset=TinyDataset(pad_every=0), collate_fn=tiny_collate)
    state = PartialState()
    if state.is_main_process:
        torch.save({k: v.detach().clone() for k, v in result.policy.state_dict().items()}, out_dir / "weights.pt")
        torch.save({"world": state.num_processes, "metrics": result.metrics}, out_dir / "info.pt")
    state.destroy_process_group()


if __name__ == "__main__":
    main()
