"""The toy policy's configuration (torch-free, like every policy config).

``ToyMLPConfig`` adds one field to :class:`pointact.policy.PolicyConfig` (chunking, state/action
sizes, normalisation, the VLM and the point-cloud recipe are inherited) and names its
``policy_type``, the tag written into ``config.json`` and read back by ``load_policy``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from pointact.policy import PolicyConfig, register_policy_config
from pointact.policy.config import check_pos_int


@register_policy_config
@dataclass
class ToyMLPConfig(PolicyConfig):
    """State + mean-pooled VLM context -> an MLP -> the action chunk ``(H, A)``; no points.

    Attributes:
        hidden: width of the MLP's hidden layer.
    """

    policy_type: ClassVar[str] = "toy_mlp"

    hidden: int = 64

    def __post_init__(self) -> None:
        super().__post_init__()
        check_pos_int(self, "hidden")

    @property
    def uses_points(self) -> bool:
        return False  # the data pipeline then builds no point cloud for it
