"""Keyframe discovery on RLBench demonstrations: the shared rule of :mod:`pointact.data.keyframes`
fed with the recorded gripper state and joint velocities (rad/s)."""

from __future__ import annotations

from pointact.data.keyframes import discover_keyframes, next_keyframe_index

__all__ = ["discover_keyframes", "next_keyframe_index"]
