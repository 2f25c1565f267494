"""Tests of sphere_jax.synthetic.noise (the --depth_noise flag) through the scene sampler.

Oracle: the same frame rendered without noise; the noise changes depth only.
"""

import numpy as np
from synthetic_files import MODELS, SEED

from sphere_jax.synthetic import scene


def test_depth_noise_keeps_the_scene_and_adds_holes():
  clean = scene.sample_frame(SEED, "train", 1, MODELS)
  noisy = scene.sample_frame(SEED, "train", 1, MODELS, depth_noise=True)
  np.testing.assert_array_equal(clean.rgb, noisy.rgb)
  np.testing.assert_array_equal(clean.mask, noisy.mask)
  both = (clean.depth > 0) & (noisy.depth > 0)
  diff = np.abs(clean.depth[both].astype(np.int32) - noisy.depth[both])
  assert 0.3 < np.mean(diff) < 10.0  # millimetres
  assert np.count_nonzero(noisy.depth == 0) > np.count_nonzero(clean.depth == 0) + 500
