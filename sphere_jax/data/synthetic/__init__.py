"""Procedural scenes of the six NOCS categories, rendered and written in the CAMERA25 layout.

`python -m sphere_jax.data.synthetic --out DIR --train N --test M --seed S` (or `generate`)
writes the dataset; `scene.sample_frame` + `labels.annotate` give one image in memory.
"""

from sphere_jax.data.synthetic.dataset import generate

__all__ = ["generate"]
