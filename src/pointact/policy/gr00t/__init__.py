"""GR00T(arch) baselines: a DiT flow-matching action expert, optionally reading PTv3 point tokens.

- ``configuration_gr00t``: ``Gr00tConfig`` (torch-free);
- ``modeling_gr00t``: ``Gr00tPolicy``, ``DiTBlock``.

Use the public names from ``pointact.policy``; this package imports nothing itself, so importing a
config never loads torch.
"""
