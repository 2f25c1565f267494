"""Tests of data.sample against NumPy float64 oracles and the reference `get_bbox` rule."""

import math
from fractions import Fraction

import cv2
import numpy as np
import pytest

from sphere_jax.data import sample as sample_lib
from sphere_jax.data.types import InstanceRecord

INTRINSICS = np.array([577.5, 577.5, 319.5, 239.5], np.float32)  # CAMERA


def make_record(
  height=480, width=640, box=(200, 300, 260, 350), holes=0.2, seed=0, rgb=None, source="mem/0"
):
  """A box-shaped instance on a 640x480 image with holes in its depth."""
  rng = np.random.default_rng(seed)
  y1, x1, y2, x2 = box
  mask = np.zeros((height, width), bool)
  mask[y1:y2, x1:x2] = True
  depth = np.where(mask, 0.6 + 0.1 * rng.random((height, width)), 0.0).astype(np.float32)
  depth[rng.random((height, width)) < holes] = 0.0  # invalid depth inside and outside the mask
  depth[~mask & (rng.random((height, width)) < 0.5)] = 1.5  # background depth: not the instance
  if rgb is None:
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
  return InstanceRecord(
    source=source,
    rgb=rgb,
    depth=depth,
    mask=mask,
    intrinsics=INTRINSICS,
    bbox=np.array(box, np.int32),
    category=3,
    rotation=np.eye(3, dtype=np.float32)[[1, 0, 2]] * np.array([1, 1, -1], np.float32),
    translation=np.array([0.01, -0.02, 0.65], np.float32),
    size=np.array([0.1, 0.2, 0.1], np.float32),
    symmetric=True,
    handle_visible=False,
  )


def reference_get_bbox(bbox, img_width=480, img_length=640):
  """AG-Pose `utils/housecat6d_utils.py get_bbox`, transcribed step by step (the oracle)."""
  y1, x1, y2, x2 = bbox
  window_size = (max(y2 - y1, x2 - x1) // 40 + 1) * 40
  window_size = min(window_size, 440)
  center = [(y1 + y2) // 2, (x1 + x2) // 2]
  rmin = center[0] - int(window_size / 2)
  rmax = center[0] + int(window_size / 2)
  cmin = center[1] - int(window_size / 2)
  cmax = center[1] + int(window_size / 2)
  if rmin < 0:
    rmax += -rmin
    rmin = 0
  if cmin < 0:
    cmax += -cmin
    cmin = 0
  if rmax > img_width:
    rmin -= rmax - img_width
    rmax = img_width
  if cmax > img_length:
    cmin -= cmax - img_length
    cmax = img_length
  return rmin, rmax, cmin, cmax


def recover_pixels(sample, record):
  """Image (row, col) of each point, by projecting it back with the intrinsics."""
  fx, fy, cx, cy = (float(c) for c in record.intrinsics)
  p = sample.points.astype(np.float64)
  u = np.rint(p[:, 0] * fx / p[:, 2] + cx).astype(int)
  v = np.rint(p[:, 1] * fy / p[:, 2] + cy).astype(int)
  return v, u


def backproject_oracle(record, v, u):
  """float64 loop: x = (u - cx) z / fx, y = (v - cy) z / fy."""
  fx, fy, cx, cy = (float(c) for c in record.intrinsics)
  out = []
  for vi, ui in zip(v, u):
    z = float(record.depth[vi, ui])
    out.append([(ui - cx) * z / fx, (vi - cy) * z / fy, z])
  return np.array(out)


def test_points_are_the_backprojection_of_valid_mask_pixels():
  record = make_record()
  valid = record.mask & (record.depth > 0)
  assert valid.sum() > 1024
  sample = sample_lib.sample_instance(record, 1024, 224, np.random.default_rng(1))
  v, u = recover_pixels(sample, record)
  assert valid[v, u].all()  # only mask pixels with valid depth
  np.testing.assert_allclose(sample.points, backproject_oracle(record, v, u), rtol=0, atol=1e-6)
  np.testing.assert_array_equal(sample.rgb * 255.0, record.rgb[v, u].astype(np.float32))
  # More candidates than points: drawn without replacement.
  assert len(set(zip(v.tolist(), u.tolist()))) == 1024


@pytest.mark.parametrize("extra", [0, 100])
def test_with_replacement_when_not_more_candidates_than_points(extra):
  record = make_record(box=(100, 100, 140, 140), holes=0.0)
  count = int((record.mask & (record.depth > 0)).sum())  # 1600
  sample = sample_lib.sample_instance(record, count + extra, 64, np.random.default_rng(2))
  v, u = recover_pixels(sample, record)
  assert sample.points.shape == (count + extra, 3)
  assert (record.mask & (record.depth > 0))[v, u].all()
  # VI-Net draws with replacement when len(choose) <= sample_num: duplicates appear.
  assert len(set(zip(v.tolist(), u.tolist()))) < count + extra


def test_sixteen_pixel_rule_and_skip_reasons():
  base = make_record(holes=0.0)
  skips = sample_lib.skip_log()

  def with_valid(n):
    depth = np.zeros_like(base.depth)
    rows, cols = np.nonzero(base.mask)
    depth[rows[:n], cols[:n]] = 0.7
    return base._replace(depth=depth)

  rng = np.random.default_rng(0)
  assert sample_lib.sample_instance(with_valid(16), 32, 32, rng, skips) is None
  assert sample_lib.sample_instance(with_valid(17), 32, 32, rng, skips) is not None
  assert sample_lib.sample_instance(with_valid(0), 32, 32, rng, skips) is None
  empty = base._replace(mask=np.zeros_like(base.mask))
  assert sample_lib.sample_instance(empty, 32, 32, rng, skips) is None
  assert dict(skips.counts) == {"few_pixels": 1, "no_depth": 1, "empty_mask": 1}
  assert len(skips) == 3
  np.testing.assert_array_equal(skips.as_array(), [1, 1, 1, 0])  # SKIP_REASONS order
  assert skips.files()["few_pixels"] == ["mem/0"]


def test_crop_window_matches_reference_get_bbox():
  rng = np.random.default_rng(0)
  for height, width in ((480, 640), (852, 1096)):
    for _ in range(400):
      y1, y2 = np.sort(rng.integers(0, height + 1, 2))
      x1, x2 = np.sort(rng.integers(0, width + 1, 2))
      y2, x2 = max(y2, y1 + 1), max(x2, x1 + 1)
      box = (int(y1), int(x1), int(y2), int(x2))
      got = sample_lib.crop_window(np.array(box), height, width)
      assert got == reference_get_bbox(box, height, width), box
      rmin, rmax, cmin, cmax = got
      assert rmax - rmin == cmax - cmin <= 440
      assert 0 <= rmin and rmax <= height and 0 <= cmin and cmax <= width


def test_crop_window_hand_cases():
  # Longest side 60 -> (60 // 40 + 1) * 40 = 80, centred on (125, 230).
  assert sample_lib.crop_window(np.array([100, 200, 150, 260]), 480, 640) == (85, 165, 190, 270)
  # Exactly 40 -> 80 (the rule always rounds up past the side).
  assert sample_lib.crop_window(np.array([0, 0, 40, 40]), 480, 640) == (0, 80, 0, 80)
  # Near the bottom-right corner: shifted inside, not shrunk.
  assert sample_lib.crop_window(np.array([450, 620, 480, 640]), 480, 640) == (440, 480, 600, 640)
  # Larger than 440: capped.
  assert sample_lib.crop_window(np.array([0, 0, 470, 600]), 480, 640) == (15, 455, 80, 520)
  # An image smaller than the window keeps a square window inside it.
  assert sample_lib.crop_window(np.array([10, 10, 30, 50]), 64, 96) == (0, 64, 0, 64)


def test_remap_pixel_index_is_exact_floor():
  for window in (40, 80, 160, 320, 440):
    rows = np.arange(window)
    cols = rows[::-1]
    got = sample_lib.remap_pixel_index(rows, cols, window, 224)
    want = [
      math.floor(Fraction(int(r) * 224, window)) * 224 + math.floor(Fraction(int(c) * 224, window))
      for r, c in zip(rows, cols)
    ]
    np.testing.assert_array_equal(got, want)
    assert got.min() >= 0 and got.max() < 224 * 224


def test_pixel_index_points_at_the_points_crop_pixel():
  # Red grows with the row, green with the column: a swapped or shifted index shows at once.
  height, width = 480, 640
  rows, cols = np.mgrid[0:height, 0:width]
  rgb = np.stack([2 * (rows % 120), 2 * (cols % 120), np.full_like(rows, 90)], -1).astype(np.uint8)
  box = (130, 250, 190, 330)  # longest side 80 -> window 120 = one gradient period
  record = make_record(box=box, rgb=rgb, holes=0.1)
  sample = sample_lib.sample_instance(record, 512, 48, np.random.default_rng(3))
  rmin, rmax, cmin, cmax = sample_lib.crop_window(record.bbox, height, width)
  assert (rmin, rmax, cmin, cmax) == (100, 220, 230, 350)
  np.testing.assert_array_equal(sample.image, cv2.resize(rgb[rmin:rmax, cmin:cmax], (48, 48)))
  v, u = recover_pixels(sample, record)
  np.testing.assert_array_equal(
    sample.pixel_index, ((v - rmin) * 48 // 120) * 48 + (u - cmin) * 48 // 120
  )
  # The resized crop's pixel at the index has about the point's colour (2.5 px per crop pixel,
  # 2 levels per pixel: within 2 * 2.5 levels, except at the wrap of the gradient).
  crop_colour = sample.image.reshape(-1, 3)[sample.pixel_index].astype(np.float32)
  err = np.abs(crop_colour - sample.rgb * 255.0)[:, :2]
  inside = (v % 120 >= 5) & (v % 120 < 115) & (u % 120 >= 5) & (u % 120 < 115)
  assert inside.sum() > 400
  assert err[inside].max() <= 5.0


def test_targets_and_shapes_come_from_the_record():
  record = make_record()
  s = sample_lib.sample_instance(record, 256, 64, np.random.default_rng(0))
  assert s.points.shape == (256, 3) and s.points.dtype == np.float32
  assert s.rgb.shape == (256, 3) and s.rgb.dtype == np.float32
  assert s.pixel_index.shape == (256,) and s.pixel_index.dtype == np.int32
  assert s.image.shape == (64, 64, 3) and s.image.dtype == np.uint8
  assert s.category == 3 and s.category.dtype == np.int32
  np.testing.assert_array_equal(s.rotation, record.rotation)
  np.testing.assert_array_equal(s.translation, record.translation)
  np.testing.assert_array_equal(s.size, record.size)
  assert bool(s.symmetric) and not bool(s.handle_visible)
  empty = sample_lib.empty_sample(256, 64)
  for a, b in zip(s, empty):
    assert a.shape == b.shape and a.dtype == b.dtype


def test_sample_for_test_is_deterministic_per_seed_and_index():
  record = make_record()
  a = sample_lib.sample_for_test(record, 128, 32, seed=7, index=3)
  b = sample_lib.sample_for_test(record, 128, 32, seed=7, index=3)
  c = sample_lib.sample_for_test(record, 128, 32, seed=8, index=3)
  d = sample_lib.sample_for_test(record, 128, 32, seed=7, index=4)
  np.testing.assert_array_equal(a.points, b.points)
  assert not np.array_equal(a.points, c.points)
  assert not np.array_equal(a.points, d.points)


def test_bad_record_names_its_source():
  record = make_record(source="data/camera/train/00000/0003")
  with pytest.raises(ValueError, match="00000/0003.*mask"):
    sample_lib.sample_instance(
      record._replace(mask=record.mask[:10]), 64, 32, np.random.default_rng(0)
    )
  with pytest.raises(ValueError, match="00000/0003.*empty bbox"):
    sample_lib.sample_instance(
      record._replace(bbox=np.array([5, 5, 5, 9])), 64, 32, np.random.default_rng(0)
    )


def test_a_window_instance_that_does_not_fit_together_is_named():
  from sphere_jax.data.types import WindowInstance

  good = WindowInstance(
    source="scene/7", rgb=np.zeros((8, 8, 3), np.uint8), mask_index=np.arange(20),
    mask_depth=np.full(20, 0.5, np.float32), crop=None, intrinsics=np.array([500.0, 500, 4, 4]),
    bbox=np.array([0, 0, 8, 8], np.int32), category=1, rotation=np.eye(3, dtype=np.float32),
    translation=np.zeros(3, np.float32), size=np.ones(3, np.float32), symmetric=False,
    handle_visible=True,
  )  # fmt: skip
  assert sample_lib.sample_window(good, 16, 4, np.random.default_rng(0)).points.shape == (16, 3)
  for bad in (good._replace(mask_index=np.arange(70, 90)), good._replace(mask_depth=np.ones(3))):
    with pytest.raises(ValueError, match="bad WindowInstance from 'scene/7'"):
      sample_lib.sample_window(bad, 16, 4, np.random.default_rng(0))
  skips = sample_lib.skip_log()
  assert sample_lib.sample_window(good._replace(mask_depth=np.zeros(20, np.float32)), 16, 4,
                                  np.random.default_rng(0), skips) is None  # fmt: skip
  assert skips.files()["no_depth"] == ["scene/7"]
