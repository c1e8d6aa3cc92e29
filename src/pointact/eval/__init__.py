"""Rollout harnesses, success statistics, plots and videos."""
