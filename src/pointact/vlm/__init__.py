"""Frozen Qwen2.5-VL backbone through transformers, the offline tiny build, and the feature cache."""
