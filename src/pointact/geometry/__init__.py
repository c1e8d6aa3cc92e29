"""Frames, cameras, back-projection, crops, voxel keys, sampling and rotation conventions."""
