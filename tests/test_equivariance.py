"""sphere_jax.eval.equivariance (+ _render): the figures on hand-made cases, the controls on a
random network, and the render mode with an ideal estimator (the renders' own NOCS)."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from procrustes_oracle import umeyama_np

from sphere_jax.config import load_config_file
from sphere_jax.data.types import Sample
from sphere_jax.eval import equivariance, equivariance_render
from sphere_jax.inference import Predictor, model_inputs
from sphere_jax.models import build, functional
from sphere_jax.synthetic import raster
from sphere_jax.testing import so3

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _fake(rotation, cells, occupied, cell_map):
  b = len(rotation)
  return {
    "feature:radius": np.ones((b, 5, 1)),
    "cells": cells,
    "encoded": cells,
    "nocs": cells,
    "occupied": occupied,
    "rotation": rotation,
    "rotation_all_pairs": rotation,
    "cell_map": cell_map,
  }


def test_compare_gives_zero_for_equivariant_outputs_and_the_angle_otherwise():
  rng = np.random.default_rng(0)
  r = so3.haar_rotations(2, 1)
  g = so3.haar_rotations(1, 2)[0]
  cells = rng.standard_normal((2, 6, 3))
  perm = np.array([3, 0, 1, 2, 5, 4])  # g carries anchor m into cell perm[m]
  moved = np.empty_like(cells)
  moved[:, perm] = cells
  occupied = cells[..., 0] > 0
  moved_occupied = np.empty_like(occupied)
  moved_occupied[:, perm] = occupied
  base = _fake(r, cells, occupied, None)
  same = equivariance.compare(base, _fake(g @ r, moved, moved_occupied, perm), g, np.zeros(2, bool))
  for key in ("rotation_deg", "rotation_all_pairs_deg", "anchor:cells", "feature:radius"):
    np.testing.assert_allclose(same[key], 0.0, atol=1e-6)
  np.testing.assert_array_equal(same["occupancy_agreement"], 1.0)
  # Off by 30 deg about the object's own y axis: 30 for an asymmetric class, 0 for a symmetric.
  spun = g @ r @ so3.axis_angle("y", 30)
  off = equivariance.compare(
    base, _fake(spun, moved, moved_occupied, perm), g, np.array([0, 1], bool)
  )
  np.testing.assert_allclose(off["rotation_deg"], [30.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(off["rotation_full_deg"], [30.0, 30.0], atol=1e-6)
  # Anchor figure: the cells read without moving them are off by their relative RMS.
  stale = equivariance.compare(base, _fake(g @ r, cells, occupied, perm), g, np.zeros(2, bool))
  want = np.sqrt(((cells[:, perm] - cells) ** 2).sum((1, 2)) / (cells**2).sum((1, 2)))
  np.testing.assert_allclose(stale["anchor:cells"], want)


def _random_predictor():
  config = load_config_file(os.path.join(REPO, "configs", "synthetic.py:size=tiny"))
  model = build.pose_model(config.model, rngs=nnx.Rngs(params=0, dropout=1), pretrained=False)
  return Predictor(config, *functional.split_model(model))


def _samples(count, n=128, crop=32):
  rng = np.random.default_rng(3)
  out = []
  for i in range(count):
    d = rng.standard_normal((n, 3))
    points = 0.08 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.0, 0.0, 0.6]
    out.append(
      Sample(
        points.astype(np.float32),
        rng.uniform(0, 1, (n, 3)).astype(np.float32),
        rng.integers(0, crop * crop, n).astype(np.int32),
        rng.integers(0, 256, (crop, crop, 3)).astype(np.uint8),
        np.asarray(i % 6, np.int32),
        np.eye(3, dtype=np.float32),
        np.zeros(3, np.float32),
        np.full(3, 0.1, np.float32),
        np.asarray(i % 6 in (0, 1, 3)),
        np.asarray(True),
      )
    )
  return out


def test_random_network_controls():
  """Without the position embedding the network is exactly equivariant under the grid's
  symmetries (cells, NOCS, the all-pairs fit), not under Haar rotations (cells are then only
  the nearest ones); RANSAC draws by cell index, so its result is not."""
  predictor = equivariance.without_position_embedding(_random_predictor())
  samples = _samples(4)
  instances = [equivariance.Instance("x", int(s.category), bool(s.symmetric)) for s in samples]
  # The measured path is the inference path: the same NOCS as predict_samples for g = I.
  config = predictor.config
  fn = equivariance.stage_function(
    predictor.model_def,
    num_hypotheses=config.eval.ransac_hypotheses,
    sample_size=config.eval.ransac_sample_size,
  )
  inputs = model_inputs(samples, predictor.seed)
  stages = fn(predictor.weights, inputs, jnp.eye(3))
  np.testing.assert_allclose(stages["nocs"], predictor.predict_samples(samples).nocs, atol=1e-6)

  out = equivariance.measure(predictor, samples, instances, num_rotations=2, fn=fn)
  sym, haar = out["symmetries"], out["haar"]
  assert len(sym["instance"]) == 4 * 7 and len(haar["instance"]) == 4 * 2
  assert max(sym["anchor:cells"]) < 1e-6 and max(sym["anchor:nocs"]) < 1e-4
  assert max(sym["rotation_all_pairs_deg"]) < 0.05 and min(sym["occupancy_agreement"]) == 1
  assert min(haar["anchor:cells"]) > 0.05 and max(haar["feature:radius"]) < 1e-5
  assert out["grid"]["name"] == "healpix" and len(out["grid"]["symmetries"]) == 8


class _OraclePredictor:
  """An ideal estimator: fits the rendered NOCS map to the rendered depth (float64 Umeyama)."""

  def __init__(self):
    self.frames = []

  def predict(self, rgb, depth, intrinsics, masks, class_ids, *, symmetric, depth_scale):
    frame = self.frames[-1]
    rays = raster.pixel_rays(raster.CAMERA25)
    pixels = np.flatnonzero(masks[0].ravel() & (frame.depth.ravel() > 0))
    points = frame.depth.ravel()[pixels, None] * depth_scale * rays[pixels]
    _, rotation, _ = umeyama_np(frame.nocs.reshape(-1, 3)[pixels] - 0.5, points)

    class Pose:
      pass

    pose = Pose()
    pose.rotation = rotation
    return [pose]


@pytest.mark.parametrize("mode", equivariance_render.MODES)
def test_render_mode_gives_zero_for_an_ideal_estimator(mode, monkeypatch):
  oracle = _OraclePredictor()
  render = equivariance_render.Setup.render

  def recorded(self, rotation):
    oracle.frames.append(render(self, rotation))
    return oracle.frames[-1]

  monkeypatch.setattr(equivariance_render.Setup, "render", recorded)
  out = equivariance_render.measure_renders(
    oracle, num_objects=2, rotations_per_object=2, mode=mode, seed=4
  )
  rec = out["records"]
  assert out["skipped"] == 0 and len(rec["instance"]) == 4 and rec["category"] == [0, 0, 1, 1]
  assert max(rec["turn_deg"]) > 5  # the object really turned
  # Depth in whole millimetres: a fit on a 0.2 m object is good to a fraction of a degree.
  assert max(rec["equivariance_deg"]) < 1 and max(rec["error_base_deg"]) < 1
  assert max(rec["error_turned_deg"]) < 1
  frames = oracle.frames
  assert not np.array_equal(frames[0].mask, frames[1].mask)  # the view changed with the pose


def test_render_setup_keeps_the_object_clear_of_the_table():
  setup = equivariance_render.Setup(0, 4)  # a laptop, the largest category
  frame = setup.render(so3.axis_angle("x", 90) @ setup.rotation)
  assert (frame.mask == 1).sum() > 1000
  # Object centre height above the table (world y) exceeds half the diagonal.
  centre_world = setup.r_wc.T @ setup.translation + setup.view.eye
  assert centre_world[1] > 0.5 * setup.scale
  with pytest.raises(ValueError, match="render mode"):
    equivariance_render.measure_renders(None, mode="tumble")


def test_without_position_embedding_zeroes_only_the_embedding():
  predictor = _random_predictor()
  zeroed = equivariance.without_position_embedding(predictor)
  before = jax.tree_util.tree_leaves_with_path(predictor.weights[0])
  after = dict(jax.tree_util.tree_leaves_with_path(zeroed.weights[0]))
  changed = [jax.tree_util.keystr(p) for p, v in before if not np.array_equal(v, after[p])]
  assert len(changed) == 1 and "pos_embed" in changed[0]
