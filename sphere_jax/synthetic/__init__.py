"""Procedural scenes of the six NOCS categories, rendered and written in the CAMERA25 layout.

`python -m sphere_jax.cli.synthetic --out DIR [--train N --test M --seed S]` (or `generate`)
writes the dataset; `scene.sample_frame` + `labels.annotate` give one image in memory.
`--difficulty hard` (module `hard`) writes the hard split: extra occluders, Kinect-like depth
noise and holes, and imperfect segmentation-results masks, the ground truth kept exact; e.g.
`--out data/synthetic_hard --train 0 --test 100 --train_models 1` is the standard test split's
scenes (same seed and --val_models) made hard.
"""

from sphere_jax.synthetic.dataset import generate

__all__ = ["generate"]
