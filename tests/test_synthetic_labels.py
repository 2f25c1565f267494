"""Tests of sphere_jax.synthetic.labels: the visible-pixel filter and mug-handle visibility.

Oracle: hand-made frames with known counts of visible, handle and valid-depth pixels on either
side of each threshold.
"""

import numpy as np

from sphere_jax.synthetic import labels, render, shapes


def _fake_frame(mug_pixels, handle_pixels, valid_pixels):
  """A frame with one mug: mug_pixels visible, the first handle_pixels on the handle."""
  model = shapes.build_model(0, "train", 5, 0)
  mask = np.full((480, 640), 255, np.uint8)
  part = np.full((480, 640), -1, np.int8)
  depth = np.zeros((480, 640), np.uint16)
  flat = np.arange(mug_pixels)
  mask.reshape(-1)[flat] = 1
  part.reshape(-1)[flat] = 0
  part.reshape(-1)[flat[:handle_pixels]] = shapes.MUG_HANDLE_PART
  depth.reshape(-1)[flat[:valid_pixels]] = 700
  inst = render.Instance(1, model, 0.15, np.eye(3), np.array([0, 0, 0.7]), None)
  return render.Frame(None, depth, mask, None, part, [inst])


def test_label_filter_and_handle_visibility():
  assert labels.annotate(_fake_frame(1000, 0, labels.MIN_PIXELS - 1)).instance_ids == []
  ann = labels.annotate(_fake_frame(1000, 29, labels.MIN_PIXELS))
  assert ann.instance_ids == [1] and ann.handle_visibility == [0]  # 29 < 3 % of 1000
  assert labels.annotate(_fake_frame(1000, 30, 1000)).handle_visibility == [1]
  assert labels.annotate(_fake_frame(200, 15, 200)).handle_visibility == [0]  # < 16 pixels
  assert labels.annotate(_fake_frame(200, 16, 200)).handle_visibility == [1]
