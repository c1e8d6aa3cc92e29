"""PointACT (point-action expert + heads), the ablation baselines, save/load."""
