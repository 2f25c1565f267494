"""Tests of data.formats.images `fill_missing` (against the predecessors' algorithm, written out)
and of which depth images the datasets fill and compose (CAMERA as REAL; CAMERA25 test depth)."""

import os
import shutil

import cv2
import numpy as np
import pytest
from nocs_fixture import COMPOSED_BACKGROUND_MM, build_nocs_fixture

from sphere_jax.config import load_config_file
from sphere_jax.data import datasets
from sphere_jax.data.formats import images, nocs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

FULL = {k: np.ones((k, k), np.uint8) for k in (5, 9)}


def _cross(k):
  kernel = np.zeros((k, k), np.uint8)
  kernel[k // 2, :] = kernel[:, k // 2] = 1
  return kernel


def reference_fill_missing(depth_mm):
  """JiehongLin/VI-Net (= Leeiieeo/AG-Pose) `utils/data_utils.py` `fill_missing(dpt, 1000, 1)`:
  `fill_in_multiscale(max_depth=3.0, extrapolate=False, blur_type='bilateral')` on metres,
  step by step as the reference writes it (s1 .. s8), back to millimetres."""
  depths_in = np.float32(depth_mm / 1000.0 * 1)
  max_depth = 3.0
  near = (depths_in > 0.01) & (depths_in <= 1.0)
  med = (depths_in > 1.0) & (depths_in <= 2.0)
  far = depths_in > 2.0
  s1 = np.copy(depths_in)
  valid = s1 > 0.01
  s1[valid] = max_depth - s1[valid]
  dilated_far = cv2.dilate(np.multiply(s1, far), _cross(3))
  dilated_med = cv2.dilate(np.multiply(s1, med), _cross(5))
  dilated_near = cv2.dilate(np.multiply(s1, near), _cross(7))
  s2 = np.copy(s1)
  s2[dilated_far > 0.01] = dilated_far[dilated_far > 0.01]
  s2[dilated_med > 0.01] = dilated_med[dilated_med > 0.01]
  s2[dilated_near > 0.01] = dilated_near[dilated_near > 0.01]
  s3 = cv2.morphologyEx(s2, cv2.MORPH_CLOSE, FULL[5])
  s4 = np.copy(s3)
  blurred = cv2.medianBlur(s3, 5)
  valid = s3 > 0.01
  s4[valid] = blurred[valid]
  top_mask = np.ones(depths_in.shape, dtype=bool)
  for col in range(s4.shape[1]):
    top_mask[0 : np.argmax(s4[:, col] > 0.01), col] = False
  empty = ~(s4 > 0.01) & top_mask
  dilated = cv2.dilate(s4, FULL[9])
  s5 = np.copy(s4)
  s5[empty] = dilated[empty]
  s6 = np.copy(s5)
  top_mask = np.ones(s5.shape, dtype=bool)
  top_rows = np.argmax(s5 > 0.01, axis=0)
  for col in range(s5.shape[1]):
    top_mask[0 : top_rows[col], col] = False
  s7 = np.copy(s6)
  for _ in range(6):
    empty = (s7 < 0.01) & top_mask
    dilated = cv2.dilate(s7, FULL[5])
    s7[empty] = dilated[empty]
  blurred = cv2.medianBlur(s7, 5)
  valid = (s7 > 0.01) & top_mask
  s7[valid] = blurred[valid]
  blurred = cv2.bilateralFilter(s7, 5, 0.5, 2.0)
  s7[valid] = blurred[valid]
  s8 = np.copy(s7)
  valid = np.where(s8 > 0.01)
  s8[valid] = max_depth - s8[valid]
  return s8 / 1 * 1000.0


def _holey_depth(seed):
  """uint16 mm: three objects (near, med, far bins), a background plane, random pixel holes,
  a block hole, and empty rows above the first valid pixel of some columns."""
  rng = np.random.default_rng(seed)
  depth = np.full((60, 80), 2600, np.float64)
  depth[10:30, 5:30] = 650 + 40 * rng.random((20, 25))
  depth[25:50, 35:55] = 1400 + 30 * rng.random((25, 20))
  depth[5:20, 60:78] = 900
  depth[rng.random(depth.shape) < 0.15] = 0
  depth[35:44, 8:20] = 0
  depth[:12, 40:70] = 0
  return depth.astype(np.uint16)


@pytest.mark.parametrize("seed", [0, 1])
def test_fill_missing_matches_the_reference_algorithm(seed):
  mm = _holey_depth(seed)
  got = images.fill_missing(mm.astype(np.float32) / 1000.0)
  want = reference_fill_missing(mm) / 1000.0
  # The one documented difference: what the reference leaves negative is 0 here (its own
  # `depth > 0` validity test treats both alike).
  want = np.maximum(want, 0.0)
  np.testing.assert_allclose(got, want, atol=2e-6)
  holes = mm == 0
  holes[:12, 40:70] = False  # above the first valid pixel: never filled
  assert holes.sum() > 500 and (got[holes] > 0).mean() > 0.95  # the holes did get filled
  assert (got[:5, 45:65] == 0).all()  # never above a column's first valid pixel


@pytest.fixture(scope="module")
def nocs_root(tmp_path_factory):
  """The NOCS fixture, plus a composed depth for the CAMERA25 test image (as the official
  camera_full_depths/val/...): holes in it, a background where the raw depth has none."""
  root = str(tmp_path_factory.mktemp("nocs_depth"))
  build_nocs_fixture(root)
  raw = images.load_depth(os.path.join(root, "camera", "val", "00000", "0000_depth.png"))
  mm = np.where(raw > 0, np.round(raw * 1000), COMPOSED_BACKGROUND_MM).astype(np.uint16)
  mm[::7, ::5] = 0  # sensor-like holes for the filling to close
  path = os.path.join(root, "camera_full_depths", "val", "00000", "0000_composed.png")
  os.makedirs(os.path.dirname(path), exist_ok=True)
  assert cv2.imwrite(path, mm)
  return root


def _config(name, root):
  config = load_config_file(os.path.join(ROOT, "configs", f"{name}.py"))
  config.data.root = root
  config.data.test_masks = "gt"  # the fixture's CAMERA25 pickle has no Mask R-CNN block
  config.data.test_results = ""  # the fixture's folders: segmentation_results/<dataset>
  return config


@pytest.mark.parametrize("name", ["camera25", "real275"])
def test_paper_configs_fill_camera_training_depth_as_real(nocs_root, name):
  # AG-Pose fills every depth image it reads; VI-Net every training image for REAL275.
  sources, _ = datasets.train_sources(_config(name, nocs_root))
  camera = sources[0]
  assert camera.source == "camera" and camera.depth_source == "composed" and camera.fill_holes
  assert all(s.fill_holes for s in sources)
  composed = images.load_depth(camera.depth_path(0))
  # The training reader yields crop windows: instance 0's mask pixels carry the filled depth.
  from sphere_jax.data.sample import crop_window

  window = camera[0]
  rmin, rmax, cmin, cmax = crop_window(camera._table.bbox[0], *composed.shape)
  filled = images.fill_missing(composed)[rmin:rmax, cmin:cmax].reshape(-1)
  np.testing.assert_array_equal(window.mask_depth, filled[window.mask_index])


def test_camera25_test_depth_is_composed_and_filled(nocs_root):
  config = _config("camera25", nocs_root)
  composed = images.load_depth(
    os.path.join(nocs_root, "camera_full_depths", "val", "00000", "0000_composed.png")
  )
  source = datasets.test_source(config)
  assert source.depth_source == "composed" and source.fill_holes
  np.testing.assert_array_equal(source[0].depth, images.fill_missing(composed))
  # VI-Net's CAMERA25 test depth: the raw _depth.png, unfilled.
  config.data.use_composed_depth, config.data.fill_holes_camera = False, False
  raw = images.load_depth(os.path.join(nocs_root, "camera", "val", "00000", "0000_depth.png"))
  np.testing.assert_array_equal(datasets.test_source(config)[0].depth, raw)
  # REAL275 test depth: raw and filled, whatever the CAMERA switches say.
  real = datasets.test_source(_config("real275", nocs_root))
  assert real.depth_source == "raw" and real.fill_holes


def test_missing_composed_test_depth_is_named(nocs_root, tmp_path):
  root = str(tmp_path / "copy")
  shutil.copytree(nocs_root, root)
  os.remove(os.path.join(root, "camera_full_depths", "val", "00000", "0000_composed.png"))
  source = nocs.NocsTestSource(root, "CAMERA25", use_composed_depth=True)
  with pytest.raises(FileNotFoundError, match="0000_composed.png"):
    source[0]
