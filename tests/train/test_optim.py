"""build_optimizer: fused AdamW by default, the per-tensor loop on request, same updates up to rounding."""

from __future__ import annotations

import torch
from torch import nn

from pointact.train.config import OptimConfig
from pointact.train.optim import build_optimizer


def _model() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(6, 32), nn.LayerNorm(32), nn.GELU(), nn.Linear(32, 4))


def _train(fused: bool | None, steps: int = 20) -> tuple[nn.Module, torch.optim.Optimizer]:
    model = _model()
    opt = build_optimizer(model, OptimConfig(lr=1e-2, weight_decay=0.1, fused=fused))
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        x, y = torch.randn(16, 6, generator=g), torch.randn(16, 4, generator=g)
        nn.functional.mse_loss(model(x), y).backward()
        opt.step()
        opt.zero_grad()
    return model, opt


def test_fused_by_default_on_cpu_and_the_loop_on_request():
    assert build_optimizer(_model(), OptimConfig()).defaults["fused"] is True
    assert not build_optimizer(_model(), OptimConfig(fused=False)).defaults["fused"]
    frozen = _model()
    frozen[0].weight.requires_grad_(False)
    groups = build_optimizer(frozen, OptimConfig()).param_groups
    assert [len(g["params"]) for g in groups] == [1, 4]  # decay: the matrices; no decay: biases, norm


def test_fused_updates_equal_the_loop_up_to_rounding():
    """20 AdamW steps with weight decay: the fused kernel and torch's per-tensor loop (what
    ``fused=False`` runs, bit for bit) land on the same weights within float rounding."""
    loop, _ = _train(fused=False)
    fused, opt = _train(fused=None)
    plain = _model()
    ref = torch.optim.AdamW([{"params": [p for p in plain.parameters() if p.ndim >= 2], "weight_decay": 0.1},
                             {"params": [p for p in plain.parameters() if p.ndim < 2], "weight_decay": 0.0}], lr=1e-2,
                            betas=OptimConfig().betas, eps=OptimConfig().eps)
    g = torch.Generator().manual_seed(1)
    for _ in range(20):
        x, y = torch.randn(16, 6, generator=g), torch.randn(16, 4, generator=g)
        nn.functional.mse_loss(plain(x), y).backward()
        ref.step()
        ref.zero_grad()
    moved = 0.0
    for a, b, c, init in zip(loop.parameters(), fused.parameters(), plain.parameters(), _model().parameters()):
        assert torch.equal(a, c)  # fused=False is torch's default AdamW
        torch.testing.assert_close(b, a, rtol=0, atol=1e-6)
        moved = max(moved, float((a - init).detach().abs().max()))
    assert moved > 0.05  # the steps moved the weights: the comparison is not of untouched tensors
    state = opt.state_dict()["state"]
    assert set(state[0]) == {"step", "exp_avg", "exp_avg_sq"}  # the loop's state keys: checkpoints load either way
