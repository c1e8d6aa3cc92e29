"""Thin policy client on the openpi wire protocol: numpy, msgpack and websockets only (no torch)."""
