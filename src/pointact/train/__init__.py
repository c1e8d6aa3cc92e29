"""Training loop, optimiser and schedule, atomic checkpoints with exact resume, experiment registry."""
