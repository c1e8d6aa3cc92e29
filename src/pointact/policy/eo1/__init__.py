"""EO1 / EO1+Point: the monolithic baselines (flow matching inside a fine-tuned Qwen2.5-VL)."""
