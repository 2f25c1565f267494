"""Readers of the official on-disk dataset layouts."""
