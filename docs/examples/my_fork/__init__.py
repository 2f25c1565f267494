"""A research fork of sphere-jax in one package: a loss, a grid, an image backbone, a config.

Run from the folder that holds `my_fork/` (CONTRIBUTING.md, "A fork's run, end to end").
"""
