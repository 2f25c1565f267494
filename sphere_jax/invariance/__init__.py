"""`python -m sphere_jax.invariance`: the whole model's SO(3) equivariance, measured.

The tool is sphere_jax/cli/invariance.py (also `sphere-jax invariance`); the measurement lives in
sphere_jax/eval/equivariance.py (rotations of the normalised cloud, the grid's symmetries),
equivariance_render.py (re-rendered synthetic objects) and equivariance_report.py (JSON, plot).
The figures: docs/invariance.md.
"""
