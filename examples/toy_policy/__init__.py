"""A policy added from outside pointact (docs/extending.md): three files, no change to pointact.

Import this package (``POINTACT_PLUGINS=toy_policy`` with its parent directory on ``PYTHONPATH``,
or a ``pointact.plugins`` entry point) and ``pointact train toy_mlp_metaworld`` / ``pointact eval``
know the policy.
"""

from __future__ import annotations

import dataclasses

from pointact.policy import register_policy
from pointact.train.config import OptimConfig, ScheduleConfig, TrainConfig
from pointact.train.experiments import metaworld_demo, register

from .configuration_toy import ToyMLPConfig

# the modeling class is imported when a policy is built (torch stays out of config-only imports)
register_policy("toy_mlp", "toy_policy.modeling_toy:ToyMLPPolicy")


@register("toy_mlp_metaworld", "The toy MLP policy on the Meta-World demo data (docs/extending.md)")
def toy_mlp_metaworld():
    """The demo experiment with the policy swapped: same data, VLM, optimiser and loop."""
    base = metaworld_demo()
    demo = base.policy
    policy = ToyMLPConfig(chunk_size=demo.chunk_size, n_action_steps=demo.n_action_steps, state_dim=demo.state_dim,
                          action_dim=demo.action_dim, vlm=demo.vlm, vlm_proj_dim=32, hidden=64)
    return dataclasses.replace(base, name="toy_mlp_metaworld", policy=policy)


@register("toy_mlp_reach", "The toy MLP policy on toy-reach recordings (examples/toy_reach, docs/extending.md)")
def toy_mlp_reach():
    """The toy policy on the toy robot's store (``--data.root``): its one ``front`` camera, 3-D state and action."""
    from pointact.data.config import AugmentConfig, DataConfig
    from pointact.vlm.config import VLMConfig

    policy = ToyMLPConfig(chunk_size=4, n_action_steps=2, state_dim=3, action_dim=3, vlm_proj_dim=16, hidden=64,
                          action_norm="identity",  # the robot's actions are already in [-1, 1]
                          vlm=VLMConfig(model_path="tiny", image_size=28, dtype="float32"))  # random weights, offline
    data = DataConfig(root="", vlm_cameras=("front",), augment=AugmentConfig(enabled=False), seed=0)
    return TrainConfig(name="toy_mlp_reach", policy=policy, data=data, optim=OptimConfig(lr=3e-3),
                       schedule=ScheduleConfig(warmup_steps=1), steps=60, global_batch_size=8, num_workers=0,
                       mixed_precision="no", vlm_cache_dir="{run_dir}/vlm_cache", log_every=10, ckpt_every=1000,
                       logger="none")
