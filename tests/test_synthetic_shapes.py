"""Tests of sphere_jax.synthetic.shapes: canonical frames and per-model shape variation.

Oracles: the mesh geometry measured directly (bounding boxes, part centroids, a least-squares
plane through the laptop screen).
"""

import numpy as np

from sphere_jax.synthetic import shapes


def _part_vertices(model, part):
  return model.mesh.vertices[np.unique(model.mesh.faces[model.mesh.parts == part])]


def test_canonical_frames_and_shape_variation():
  handle_reach, lid_angles, lens_lengths, neck_ratios = [], [], [], []
  for index in range(6):
    models = [shapes.build_model(0, "train", c, index) for c in range(6)]
    for m in models:  # the tight box is centred with diagonal 1
      lo, hi = m.mesh.vertices.min(0), m.mesh.vertices.max(0)
      np.testing.assert_allclose(lo + hi, 0.0, atol=1e-12)
      np.testing.assert_allclose(np.linalg.norm(hi - lo), 1.0, atol=1e-12)
    bottle, _, camera, _, laptop, mug = models
    assert _part_vertices(bottle, 1)[:, 1].min() > 0.2 or not (bottle.mesh.parts == 1).any()
    handle = _part_vertices(mug, shapes.MUG_HANDLE_PART)
    assert handle[:, 0].mean() > 0.15 and abs(handle[:, 2].mean()) < 1e-9  # at +x, in z = 0
    assert _part_vertices(camera, 2)[:, 2].min() > 0.0  # lens glass in front (+z)
    assert _part_vertices(laptop, 3)[:, 2].mean() > 0.0  # touchpad in front (+z) ...
    screen = _part_vertices(laptop, 2)
    assert screen[:, 2].mean() < 0.0 and screen[:, 1].mean() > 0.0  # ... screen up at the back
    body = _part_vertices(mug, 0)
    handle_reach.append(handle[:, 0].max() - body[:, 0].max())
    # Lid angle from the screen plane: its direction of steepest ascent in the yz-plane.
    _, _, vt = np.linalg.svd(screen[:, 1:] - screen[:, 1:].mean(0))
    up = vt[0] * np.sign(vt[0][0])
    lid_angles.append(np.degrees(np.arctan2(up[0], -up[1])))
    lens = _part_vertices(camera, 1)
    lens_lengths.append(lens[:, 2].max() - _part_vertices(camera, 0)[:, 2].max())
    neck_ratios.append(bottle.mesh.vertices[:, 0].max())
  assert np.ptp(handle_reach) > 0.05 and np.ptp(lid_angles) > 20.0
  assert np.ptp(lens_lengths) > 0.05 and np.ptp(neck_ratios) > 0.01
  assert shapes.build_model(0, "train", 5, 0).name != shapes.build_model(0, "val", 5, 0).name
