"""Learned layers (Flax NNX, used functionally)."""
