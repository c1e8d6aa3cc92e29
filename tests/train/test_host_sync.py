"""No host synchronisation per training step outside logging steps.

A CUDA-free hook: while a tiny real training run goes, every Python-level read of a tensor's value
(``.item()``, ``.tolist()``, ``.cpu()``, ``.numpy()``, ``float()``, ``int()``, ``bool()`` — each one a
device-to-host wait on a GPU) made by pointact's code or the test policy is recorded, together with
how many optimiser steps were done (an optimiser step post-hook). Reads after step ``k`` and before
step ``k + 1`` are step ``k``'s logging / checkpointing plus step ``k + 1``'s forward and backward:
they must be zero unless ``k`` is a logging step.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

import pointact
from pointact.train.trainer import train
from tests.train._tiny import TinyDataset, TinyPolicy, tiny_collate, tiny_train_config

READS = ("item", "tolist", "cpu", "numpy", "__float__", "__int__", "__bool__")
WATCHED = (str(Path(pointact.__file__).parent), str(Path(__file__).with_name("_tiny.py")))
TRAINER = str(Path(pointact.__file__).parent / "train" / "trainer.py")


class HostReads:
    """Records ``(optimiser steps done, method, file:line)`` of each read of a tensor value from ``WATCHED`` files."""

    def __init__(self) -> None:
        self.reads: list[tuple[int, str, str]] = []
        self.steps_done = 0
        self._saved: dict[str, object] = {}

    def _wrap(self, name: str, original):
        def counted(tensor, *args, **kwargs):
            caller = sys._getframe(1)
            if caller.f_code.co_filename.startswith(WATCHED):
                self.reads.append((self.steps_done, name, f"{caller.f_code.co_filename}:{caller.f_lineno}"))
            return original(tensor, *args, **kwargs)

        return counted

    def _count_step(self, optimizer, args, kwargs) -> None:
        self.steps_done += 1

    def __enter__(self) -> HostReads:
        from torch.optim.optimizer import register_optimizer_step_post_hook

        for name in READS:
            self._saved[name] = torch.Tensor.__dict__.get(name)
            setattr(torch.Tensor, name, self._wrap(name, getattr(torch.Tensor, name)))
        self._hook = register_optimizer_step_post_hook(self._count_step)
        return self

    def __exit__(self, *exc) -> None:
        self._hook.remove()
        for name, saved in self._saved.items():
            if saved is None:
                delattr(torch.Tensor, name)
            else:
                setattr(torch.Tensor, name, saved)

    def after_step(self, k: int) -> list[tuple[int, str, str]]:
        return [r for r in self.reads if r[0] == k]


@pytest.mark.parametrize("grad_accum_steps", [1, 2])
def test_training_reads_tensors_on_the_host_only_at_logging_steps(tmp_path, grad_accum_steps):
    steps, log_every = 7, 3
    cfg = tiny_train_config(tmp_path, steps=steps, log_every=log_every, ckpt_every=100, grad_accum_steps=grad_accum_steps)
    torch.manual_seed(0)
    policy = TinyPolicy(cfg.policy)
    with HostReads() as hook:
        result = train(cfg, policy=policy, dataset=TinyDataset(), collate_fn=tiny_collate, progress=False)
    assert result.step == steps and hook.steps_done == steps
    for k in range(1, steps + 1):
        reads = hook.after_step(k)
        if k % log_every == 0 or k == steps:  # logging (step 7 also writes the checkpoint: save_pretrained reads)
            assert any(where.startswith(TRAINER) for _, _, where in reads), f"step {k} logs, yet no read was seen"
        else:
            assert reads == [], f"host reads after step {k}, which does not log: {reads}"
    # a logging step reads the window's means (and the grad norm) once, not once per micro-batch
    assert len(hook.after_step(3)) == len(hook.after_step(6)) <= 4, hook.after_step(3)


def test_policy_metrics_stay_tensors():
    """``Policy.forward`` of a real PointACT policy returns its metrics as detached 0-dim tensors and reads
    nothing on the host itself (input validation off; the PTv3 point path reads its data-dependent sizes)."""
    from pointact.policy import make_policy
    from tests.policy._synth import make_batch
    from tests.policy.conftest import VARIANTS

    cfg = VARIANTS["pointact_regression"](validate_inputs=False)
    policy = make_policy(cfg)
    batch = make_batch([20, 30], state_dim=cfg.state_dim, action_dim=cfg.action_dim, chunk=cfg.chunk_size, seed=0)
    with HostReads() as hook:
        loss, metrics = policy(batch)
    assert "loss" in metrics and len(metrics) >= 2
    for name, value in metrics.items():
        assert isinstance(value, torch.Tensor) and value.ndim == 0 and not value.requires_grad, name
    torch.testing.assert_close(metrics["loss"], loss.detach(), rtol=0, atol=0)
    assert hook.reads, "the PTv3 point path reads sizes on the host: the hook must see them"
    base = str(Path(pointact.__file__).parent / "policy" / "base.py")
    assert [r for r in hook.reads if r[2].startswith(base + ":")] == []
    assert [r for r in hook.reads if r[1] in ("item", "__float__")] == []  # no metric turned into a float
