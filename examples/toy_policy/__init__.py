"""A policy added from outside pointact (docs/extending_policy.md): three files, no change to pointact.

Import this package (``POINTACT_PLUGINS=toy_policy`` with its parent directory on ``PYTHONPATH``,
or a ``pointact.plugins`` entry point) and ``pointact train toy_mlp_metaworld`` / ``pointact eval``
know the policy.
"""

from __future__ import annotations

import dataclasses

from pointact.policy import register_policy
from pointact.train.experiments import metaworld_demo, register

from .configuration_toy import ToyMLPConfig

# the modeling class is imported when a policy is built (torch stays out of config-only imports)
register_policy("toy_mlp", "toy_policy.modeling_toy:ToyMLPPolicy")


@register("toy_mlp_metaworld", "The toy MLP policy on the Meta-World demo data (docs/extending_policy.md)")
def toy_mlp_metaworld():
    """The demo experiment with the policy swapped: same data, VLM, optimiser and loop."""
    base = metaworld_demo()
    demo = base.policy
    policy = ToyMLPConfig(chunk_size=demo.chunk_size, n_action_steps=demo.n_action_steps, state_dim=demo.state_dim,
                          action_dim=demo.action_dim, vlm=demo.vlm, vlm_proj_dim=32, hidden=64)
    return dataclasses.replace(base, name="toy_mlp_metaworld", policy=policy)
