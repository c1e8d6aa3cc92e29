"""Simulator adapters (Meta-World, LIBERO, RLBench) and demonstration collection."""
