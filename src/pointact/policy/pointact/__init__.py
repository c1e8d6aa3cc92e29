"""PointACT: a frozen VLM + the PTv3 U-Net point-action expert.

- ``configuration_pointact``: ``PointACTConfig``, ``ClassificationConfig`` (torch-free);
- ``modeling_pointact``: ``PointACTPolicy``, ``PointACTExpert`` and its blocks;
- ``heads``: the chunk-regression and point-anchored keypoint-classification heads.

Use the public names from ``pointact.policy``; this package imports nothing itself, so importing a
config never loads torch.
"""
