"""Flow-matching pieces shared by the flow policies (GR00T(arch) baselines, EO1 / EO1+Point).

Convention (τ = 1 is data): ``x_τ = τ·a + (1-τ)·ε``, target velocity ``a - ε``; training draws
τ ~ Beta(a, b); inference integrates ``dx/dτ = v(x, τ)`` from noise at τ = 0 with ``n`` Euler steps.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["euler_integrate", "flow_interpolate", "inference_noise", "sample_flow_time"]


def sample_flow_time(batch_size: int, beta: tuple[float, float], device: torch.device) -> torch.Tensor:
    """Training flow times ``τ (B,)`` float32 ~ Beta(a, b) (GR00T / EO1: (1.5, 1.0))."""
    a, b = beta
    return torch.distributions.Beta(a, b).sample((batch_size,)).to(device)


def flow_interpolate(
    action: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Noisy actions ``x_τ (B, H, A)`` and the target velocity ``a - ε (B, H, A)`` at times ``tau (B,)``."""
    t = tau.view(-1, 1, 1)
    return t * action + (1 - t) * noise, action - noise


def inference_noise(
    batch_size: int, chunk_size: int, action_dim: int, seed: int | None, device: torch.device
) -> torch.Tensor:
    """Initial noise ``(B, H, A)`` for sampling: one seeded ``(H, A)`` block repeated over the batch.

    Per-sample noise drawn row by row from one seeded stream would couple batch-mates; one block
    repeated keeps every sample's result independent of the others. ``seed=None``: the global generator.
    """
    gen = None if seed is None else torch.Generator(device=device).manual_seed(seed)
    noise = torch.randn((1, chunk_size, action_dim), generator=gen, device=device)
    return noise.expand(batch_size, -1, -1)


def euler_integrate(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor, steps: int
) -> torch.Tensor:
    """Integrate ``dx/dτ = velocity(x, τ)`` from ``noise (B, H, A)`` at τ = 0 to τ = 1 in ``steps`` Euler steps.

    ``velocity(x (B, H, A), tau (B,)) -> (B, H, A)``.
    """
    x = noise
    b = noise.shape[0]
    for i in range(steps):
        tau = torch.full((b,), i / steps, device=x.device)
        x = x + velocity(x, tau) / steps
    return x
