"""Run by test_ddp_gradients.py under ``accelerate launch --multi_gpu --num_processes 2``.

Usage: ``_ddp_grad_script.py OUT_DIR RESUME_RUN_DIR``. In one process group:

- ``grads``: one step of each :data:`GRAD_CASES` configuration; the gradients the optimiser saw
  (after the DDP all-reduce) -> ``OUT_DIR/grads.pt``;
- ``split_2``: the first 2 of 4 steps of the resume configuration on 2 processes (its checkpoint is
  resumed on 1 process by the test) -> ``OUT_DIR/split_2/``, the indices each rank served ->
  ``OUT_DIR/seen_split_2_rank{r}.pt``;
- ``resume_2``: resumes ``RESUME_RUN_DIR`` (2 steps written by 1 process) to 4 steps on 2 processes ->
  final weights ``OUT_DIR/resume_2_weights.pt``, indices ``OUT_DIR/seen_resume_2_rank{r}.pt``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.train._tiny import (
    GRAD_CASES,
    RecordingDataset,
    TinyPolicy,
    grad_train_config,
    state_dict_of,
    tiny_collate,
    train_recording_gradients,
)


def _resume_cfg(run_dir: Path, steps: int):
    return grad_train_config(run_dir, steps=steps)


def main() -> None:
    out_dir, resume_dir = Path(sys.argv[1]), Path(sys.argv[2])
    from accelerate import PartialState

    from pointact.train.trainer import train

    state = PartialState(cpu=True)  # before any train(): the singleton must be the CPU process group
    rank = state.process_index
    grads = {}
    for accum, dropout in GRAD_CASES:
        cfg = grad_train_config(out_dir / f"grads_{accum}_{dropout}", grad_accum_steps=accum, dropout=dropout)
        _, steps = train_recording_gradients(cfg)
        grads[(accum, dropout)] = steps[0]

    ds = RecordingDataset(pad_every=3)
    torch.manual_seed(0)
    train(_resume_cfg(out_dir / "split_2", 2), policy=TinyPolicy(_resume_cfg(out_dir, 2).policy), dataset=ds,
          collate_fn=tiny_collate, progress=False)
    torch.save(ds.seen, out_dir / f"seen_split_2_rank{rank}.pt")

    ds = RecordingDataset(pad_every=3)
    torch.manual_seed(0)
    cfg = _resume_cfg(resume_dir, 4)
    result = train(cfg, resume=True, policy=TinyPolicy(cfg.policy), dataset=ds, collate_fn=tiny_collate, progress=False)
    torch.save(ds.seen, out_dir / f"seen_resume_2_rank{rank}.pt")
    if state.is_main_process:
        torch.save(grads, out_dir / "grads.pt")
        torch.save(state_dict_of(result.policy), out_dir / "resume_2_weights.pt")
        torch.save({"world": state.num_processes}, out_dir / "info.pt")
    state.wait_for_everyone()
    state.destroy_process_group()


if __name__ == "__main__":
    main()
