"""Tests of sphere_jax/configs/: the paper configs' key values, pinned against the paper's text.

Each value below is quoted from the paper (Ren et al., ICLR 2025: §4.1 "Implementation
Details" and the appendix "Training Details"), or, where the paper leaves it open, from the
predecessor docs/fidelity.md names. A default changed by mistake (RANSAC's 128 hypotheses cut
to 16, say) fails here, not only as a small loss of accuracy weeks later.
"""

import inspect

import numpy as np
import pytest

from sphere_jax.config import load_config_file
from sphere_jax.data import label_fit
from sphere_jax.geometry import procrustes
from sphere_jax.models import build
from sphere_jax.train import state as state_lib

PAPER_CONFIGS = ("real275", "camera25", "housecat6d")


@pytest.mark.parametrize("name", PAPER_CONFIGS)
def test_the_paper_configs_hold_the_papers_values(name):
  c = load_config_file(name)
  # §4.1: "The number of sampled points is N = 2,048."
  assert c.data.num_points == 2048
  # §4.1: "we set it [N_side] to 8, which results in M = 768 grids" (HEALPix).
  assert (c.model.grid, c.model.nside) == ("healpix", 8)
  assert build.grid(c.model).num_cells == 768
  # §4.1: "a linear layer activated by GeLU that reduces the dimension to C = 128".
  assert c.model.width == 128
  # §4.1: "The number of the Transformer encoder layers is set to L = 6 by default."
  assert c.model.num_layers == 6
  # §3.3 and the loss table: the hyperbolic L2 correspondence loss.
  assert c.loss.name == "hyperbolic_l2"
  # §4.1: "a batch size of 64 for 200K iterations".
  assert (c.train.batch_size, c.train.num_steps) == (64, 200_000)
  # Appendix: "Adam ... initial learning rate of 0.001 and a cosine annealing schedule".
  assert c.train.learning_rate == 1e-3
  # Appendix: DINOv2 ViT-S/14, "feature dimension of 384"; ColorPointNet++ "4 set abstraction
  # levels with multi-scale grouping, and the output feature dimension is 256".
  assert c.model.image_features == "dinov2" and c.model.dinov2.embed_dim == 384
  assert c.model.point_backbone == "colorpointnet2"
  assert len(c.model.pointnet2.npoints) == 4 and c.model.pointnet2.fp_mlps[0][-1] == 256
  assert all(len(r) == 2 for r in c.model.pointnet2.radii)  # multi-scale: two radii a level
  # Appendix augmentation: "Delta t ~ U(-0.02, 0.02), Delta s ~ U(0.8, 1.2), and random
  # rotational degree sampled from U(0, 20) for each axis".
  assert c.augment.translation == 0.02 and tuple(c.augment.scale) == (0.8, 1.2)
  assert c.augment.rotation_deg == 20.0
  # RANSAC: open in the paper (§3.2 "Umeyama algorithm with RANSAC"); docs/fidelity.md: 128
  # hypotheses of 5 correspondences, NOCS estimateSimilarityTransform's threshold.
  assert (c.eval.ransac_hypotheses, c.eval.ransac_sample_size) == (128, 5)


def test_the_cosine_schedule_is_the_papers_with_vinets_warm_up():
  """Appendix: initial rate 0.001, cosine annealing over the 200K iterations; the warm-up
  (x 0.001 -> x 1 over 2000 iterations) is VI-Net config/base.yaml's, which the paper's
  optimizer description follows (docs/fidelity.md)."""
  c = load_config_file("real275")
  assert c.train.warmup_steps == 2000
  schedule = state_lib.warmup_cosine_schedule(c.train)
  for step, want in (
    (0, 1e-3 * 0.001),
    (1000, 1e-3 * (0.001 + 0.999 * 0.5) * 0.5 * (1 + np.cos(np.pi * 1000 / 200_000))),
    (100_000, 1e-3 * 0.5),
    (200_000, 0.0),
  ):
    np.testing.assert_allclose(float(schedule(step)), want, rtol=1e-5, atol=1e-12)


def test_the_solvers_own_defaults_are_the_configs():
  """A call without the config's values (the label tool, a fork) gets the same RANSAC."""
  defaults = inspect.signature(procrustes.ransac_umeyama).parameters
  assert (defaults["num_hypotheses"].default, defaults["sample_size"].default) == (128, 5)
  # prepare's label fitting: NOCS / SPD estimateSimilarityTransform's 128 x 5, 10 % inliers.
  assert (label_fit.NUM_HYPOTHESES, label_fit.SAMPLE_SIZE) == (128, 5)
  assert label_fit.MIN_INLIER_RATIO == 0.1
