"""Simulator adapters (Meta-World, LIBERO, RLBench, SO-101) and demonstration collection."""
