"""GR00T(arch) flow matching: the tiny DiT fits one fixed action chunk, and the Euler sampler carries
independent noise draws onto it (the ablation rows rest on this)."""

from __future__ import annotations

import torch

from pointact.policy import make_policy

from ._synth import make_batch
from .conftest import VARIANTS

B, H, A = 16, 4, 2


def _one_chunk_batch() -> dict:
    """B copies of one sample (cloud, state, tokens, chunk): one fixed target, B flow times / noises per step."""
    batch = make_batch([20] * B, state_dim=3, action_dim=A, chunk=H, seed=3)
    for key in ("state", "vlm_tokens", "vlm_mask", "action"):
        batch[key] = batch[key][:1].expand_as(batch[key]).clone()
    batch["action_is_pad"][:] = False
    return batch


def _sampler_errors(policy, batch) -> list[float]:
    """Max |sample - chunk| for 5 independent initial noises."""
    policy.eval()
    errs = []
    for seed in range(5):
        noise = torch.randn(B, H, A, generator=torch.Generator().manual_seed(100 + seed))
        errs.append(float((policy.sample_actions(batch, noise) - batch["action"]).abs().max()))
    errs.append(float((policy.predict_action_chunk(batch) - batch["action"]).abs().max()))  # the seeded default
    return errs


def test_flow_matching_overfits_a_fixed_chunk_and_the_sampler_reproduces_it():
    torch.manual_seed(0)
    policy = make_policy(VARIANTS["gr00t"](num_inference_steps=10))
    batch = _one_chunk_batch()
    untrained = _sampler_errors(policy, batch)
    policy.train()
    steps = 250
    opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    for _ in range(steps):
        loss, metrics = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(metrics["flow_mse"])
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < first / 20, (first, last)  # the velocity field is learnt (flow MSE of noise ~ 1 + |a|^2)
    errs = _sampler_errors(policy, batch)
    # unit-variance chunk, noise draws ~3.7 away at worst: every draw integrates to within 0.6 of it, most far closer
    assert max(errs) < 0.6 and sorted(errs)[len(errs) // 2] < 0.25, errs
    assert min(untrained) > 1.0, untrained  # the untrained sampler does not (so the check can fail)
