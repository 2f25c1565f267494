"""Tests of data.augment: pose/point consistency, bounds, brute-force canonicalisation, colours."""

import colorsys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sphere_jax.config import default_config
from sphere_jax.data import augment
from sphere_jax.data.types import Sample

N, S = 256, 32


def random_rotation(rng):
  q, r = np.linalg.qr(rng.standard_normal((3, 3)))
  q = q * np.sign(np.diag(r))
  return q if np.linalg.det(q) > 0 else -q


def make_sample(seed=0, symmetric=False):
  rng = np.random.default_rng(seed)
  return Sample(
    points=(rng.normal(0, 0.05, (N, 3)) + [0.1, -0.05, 0.7]).astype(np.float32),
    rgb=rng.random((N, 3)).astype(np.float32),
    pixel_index=rng.integers(0, S * S, N).astype(np.int32),
    image=rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
    category=np.asarray(1, np.int32),
    rotation=random_rotation(rng).astype(np.float32),
    translation=np.array([0.1, -0.05, 0.7], np.float32),
    size=np.array([0.1, 0.15, 0.12], np.float32),
    symmetric=np.asarray(symmetric),
    handle_visible=np.asarray(True),
  )


def object_frame(points, rotation, translation):
  """R^T (p - t) for every point, float64."""
  return (points.astype(np.float64) - translation) @ rotation.astype(np.float64)


def oracle_euler_xyz(r):
  """Angles (a, b, c) with r = Rx(a) Ry(b) Rz(c): r02 = sin b, r12 = -sin a cos b, ..."""
  b = np.arcsin(np.clip(r[0, 2], -1, 1))
  a = np.arctan2(-r[1, 2], r[2, 2])
  c = np.arctan2(-r[0, 1], r[0, 0])
  return np.array([a, b, c])


def test_perturb_rotation_keeps_points_on_the_object_and_respects_the_bound():
  s = make_sample()
  rng = np.random.default_rng(1)
  angles = []
  for _ in range(200):
    out = augment.perturb_rotation(s, rng, max_deg=20.0)
    r = out.rotation.astype(np.float64)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-6)
    assert np.linalg.det(r) > 0
    np.testing.assert_allclose(
      object_frame(out.points, out.rotation, s.translation),
      object_frame(s.points, s.rotation, s.translation),
      atol=2e-6,
    )
    # The perturbation acts in the object frame: R' = R dR, dR = Rx Ry Rz, each |angle| <= 20.
    delta = s.rotation.astype(np.float64).T @ r
    ang = oracle_euler_xyz(delta)
    c = [np.cos(x) for x in ang]
    sn = [np.sin(x) for x in ang]
    rx = np.array([[1, 0, 0], [0, c[0], -sn[0]], [0, sn[0], c[0]]])
    ry = np.array([[c[1], 0, sn[1]], [0, 1, 0], [-sn[1], 0, c[1]]])
    rz = np.array([[c[2], -sn[2], 0], [sn[2], c[2], 0], [0, 0, 1]])
    np.testing.assert_allclose(rx @ ry @ rz, delta, atol=1e-5)
    angles.append(np.rad2deg(ang))
  angles = np.array(angles)
  assert np.abs(angles).max() <= 20.0 + 1e-3
  assert (np.abs(angles).max(axis=0) > 17.0).all()  # the whole range is used, on every axis
  np.testing.assert_array_equal(out.translation, s.translation)
  np.testing.assert_array_equal(out.size, s.size)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), max_deg=st.floats(1.0, 180.0))
def test_perturb_rotation_consistency_property(seed, max_deg):
  s = make_sample(seed)
  out = augment.perturb_rotation(s, np.random.default_rng(seed), max_deg=max_deg)
  np.testing.assert_allclose(
    object_frame(out.points, out.rotation, s.translation),
    object_frame(s.points, s.rotation, s.translation),
    atol=3e-6,
  )


def test_jitter_points_is_clipped_gaussian():
  s = make_sample()._replace(points=np.zeros((20000, 3), np.float32))
  out = augment.jitter_points(s, np.random.default_rng(0), sigma=0.001, clip=0.005)
  assert np.abs(out.points).max() <= 0.005 + 1e-9
  assert abs(out.points.std() - 0.001) < 5e-5
  wide = augment.jitter_points(s, np.random.default_rng(0), sigma=0.01, clip=0.005)
  assert np.isclose(np.abs(wide.points).max(), 0.005)  # the clip binds


def test_canonicalize_symmetric_only_touches_symmetric_samples():
  s = make_sample(5, symmetric=False)
  assert augment.canonicalize_symmetric(s) is s
  sym = s._replace(symmetric=np.asarray(True))
  out = augment.canonicalize_symmetric(sym)
  np.testing.assert_array_equal(out.points, sym.points)
  assert not np.allclose(out.rotation, sym.rotation)
  # A rotation about y alone canonicalises to the identity.
  ry = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]], np.float32)
  ident = augment.canonicalize_symmetric(sym._replace(rotation=ry)).rotation
  np.testing.assert_allclose(ident, np.eye(3), atol=1e-6)


def oracle_color_jitter(colors, order, b, c, s, h, gray_mean_source):
  """Per-pixel float64 loop with colorsys: torchvision's four steps in the given order."""

  def gray(p):
    return 0.2989 * p[..., 0] + 0.587 * p[..., 1] + 0.114 * p[..., 2]

  x = colors.astype(np.float64).copy()
  m = gray_mean_source.astype(np.float64).copy()
  for step in order:
    for arr in (x, m):
      if step == 0:
        arr[...] = np.clip(arr * b, 0, 1)
    if step == 1:
      mean = gray(m).mean()
      x = np.clip(c * x + (1 - c) * mean, 0, 1)
      m = np.clip(c * m + (1 - c) * mean, 0, 1)
    if step == 2:
      x = np.clip(s * x + (1 - s) * gray(x)[..., None], 0, 1)
      m = np.clip(s * m + (1 - s) * gray(m)[..., None], 0, 1)
    if step == 3:
      for arr in (x, m):
        flat = arr.reshape(-1, 3)
        for i, p in enumerate(flat):
          hh, ss, vv = colorsys.rgb_to_hsv(*p)
          flat[i] = colorsys.hsv_to_rgb((hh + h) % 1.0, ss, vv)
  return x, m


def test_apply_color_jitter_matches_a_colorsys_oracle():
  rng = np.random.default_rng(0)
  image = rng.random((8, 8, 3)).astype(np.float32)
  colors = rng.random((40, 3)).astype(np.float32)
  for order in ((0, 1, 2, 3), (3, 2, 1, 0), (1, 3, 0, 2)):
    params = augment.ColorJitterParams(order, 1.15, 0.85, 1.1, -0.04)
    got_img, got_col = augment.apply_color_jitter(image, colors, params)
    want_col, want_img = oracle_color_jitter(colors, order, 1.15, 0.85, 1.1, -0.04, image)
    np.testing.assert_allclose(got_img, want_img, atol=2e-5)
    np.testing.assert_allclose(got_col, want_col, atol=2e-5)


def test_color_jitter_is_consistent_between_crop_and_points_and_in_range():
  s = make_sample()
  # Point colours read from the crop itself: after jitter they must still match it.
  pix = s.image.reshape(-1, 3)[s.pixel_index]
  colors = pix.astype(np.float32) / 255.0
  rng = np.random.default_rng(0)
  for _ in range(20):
    img, col = augment.color_jitter(s.image, colors, rng, 0.4, 0.4, 0.4, 0.3)
    assert img.dtype == np.uint8 and img.shape == s.image.shape
    assert col.dtype == np.float32 and col.min() >= 0.0 and col.max() <= 1.0
    at_points = img.reshape(-1, 3)[s.pixel_index] / 255.0
    np.testing.assert_allclose(at_points, col, atol=0.5 / 255 + 1e-6)
  same_img, same_col = augment.color_jitter(s.image, colors, rng, 0, 0, 0, 0)
  np.testing.assert_array_equal(same_img, s.image)
  np.testing.assert_allclose(same_col, colors, atol=1e-7)


def test_sample_color_jitter_ranges():
  rng = np.random.default_rng(0)
  draws = [augment.sample_color_jitter(rng, 0.2, 0.3, 1.5, 0.05) for _ in range(500)]
  b = np.array([d.brightness for d in draws])
  c = np.array([d.contrast for d in draws])
  s = np.array([d.saturation for d in draws])
  h = np.array([d.hue for d in draws])
  assert b.min() >= 0.8 and b.max() <= 1.2 and b.max() - b.min() > 0.35
  assert c.min() >= 0.7 and c.max() <= 1.3
  assert s.min() >= 0.0 and s.max() <= 2.5 and s.min() < 0.1  # max(0, 1 - x)
  assert np.abs(h).max() <= 0.05 and h.min() < -0.04
  assert all(sorted(d.order) == [0, 1, 2, 3] for d in draws)
  assert len({d.order for d in draws}) > 12  # random order of the four steps
  off = augment.sample_color_jitter(rng, 0, 0.1, 0, 0)
  assert off.brightness is None and off.saturation is None and off.hue is None


def test_augment_train_with_the_default_config():
  cfg = default_config().augment
  assert cfg.image_ops == "device"
  cfg.image_ops = "host"  # the image steps here (the default leaves them to the train step)
  s = make_sample(7, symmetric=True)
  out = augment.augment_train(s, np.random.default_rng(0), cfg)
  for a, b in zip(out, s):
    assert a.shape == b.shape and a.dtype == b.dtype
  # Translation/size noise belongs to the train step: untouched here.
  np.testing.assert_array_equal(out.translation, s.translation)
  np.testing.assert_array_equal(out.size, s.size)
  # The rotated pose still carries the points (up to the 5 mm jitter clip) ...
  diff = object_frame(out.points, out.rotation, s.translation) - object_frame(
    s.points, s.rotation, s.translation
  )
  # ... modulo the symmetric canonicalisation, a rotation about the object's y axis.
  radial_before = np.hypot(*object_frame(s.points, s.rotation, s.translation)[:, [0, 2]].T)
  radial_after = np.hypot(*object_frame(out.points, out.rotation, s.translation)[:, [0, 2]].T)
  np.testing.assert_allclose(radial_after, radial_before, atol=0.005 * np.sqrt(3) + 1e-6)
  np.testing.assert_allclose(diff[:, 1], 0.0, atol=0.005 * np.sqrt(3) + 1e-6)
  # Canonical: trace(R R_y(b)) is maximal at b = 0.
  r = out.rotation.astype(np.float64)
  assert r[0, 0] + r[2, 2] >= 0 and abs(r[2, 0] - r[0, 2]) < 1e-5
  assert not np.array_equal(out.image, s.image)  # colour jitter ran
  # Switches off: identity.
  off = default_config().augment
  off.update(rotation_deg=0.0, point_jitter=0.0, color_jitter=(0.0, 0.0, 0.0, 0.0))
  off.update(canonicalize=False, rgb_noise="none")
  same = augment.augment_train(s, np.random.default_rng(0), off)
  for a, b in zip(same, s):
    np.testing.assert_array_equal(a, b)
  # Each switch is read from the section itself: only canonicalize on changes R, to the
  # canonical member of its y-orbit (a rotation about y), and touches nothing else.
  off.canonicalize = True
  canon = augment.augment_train(s, np.random.default_rng(0), off)
  rel = s.rotation.astype(np.float64).T @ canon.rotation.astype(np.float64)
  assert not np.allclose(canon.rotation, s.rotation)
  np.testing.assert_allclose(rel[:, 1], [0.0, 1.0, 0.0], atol=1e-6)
  np.testing.assert_array_equal(canon.points, s.points)
  np.testing.assert_array_equal(canon.image, s.image)
  # None is the defaults: the same draw as passing the default section.
  dflt = augment.augment_train(s, np.random.default_rng(3), None)
  for a, b in zip(
    dflt, augment.augment_train(s, np.random.default_rng(3), default_config().augment)
  ):
    np.testing.assert_array_equal(a, b)
  # image_ops='device': the same draws but for the image steps, which come last here.
  device = augment.augment_train(s, np.random.default_rng(0), default_config().augment)
  np.testing.assert_array_equal(device.image, s.image)
  np.testing.assert_array_equal(device.rgb, s.rgb)
  np.testing.assert_array_equal(device.points, out.points)
  np.testing.assert_array_equal(device.rotation, out.rotation)
  cfg.image_ops = "gpu"
  with pytest.raises(ValueError, match="augment.image_ops='gpu'"):
    augment.augment_train(s, np.random.default_rng(0), cfg)
  from sphere_jax.config import CHOICES

  assert set(CHOICES["augment.image_ops"]) == set(augment.IMAGE_OPS)


def test_rgb_noise_modes():
  s = make_sample(4)

  def run(mode, synthetic):
    cfg = default_config().augment
    cfg.rgb_noise, cfg.image_ops = mode, "host"
    return augment.augment_train(s, np.random.default_rng(0), cfg, synthetic=synthetic)

  none, full = run("none", True), run("all", False)
  assert not np.array_equal(none.image, full.image)  # the noise ran on a non-synthetic sample
  for a, b in zip(run("synthetic", False), none):  # VI-Net: real images get none
    np.testing.assert_array_equal(a, b)
  for a, b in zip(run("synthetic", True), full):
    np.testing.assert_array_equal(a, b)
  assert default_config().augment.rgb_noise == "all"  # AG-Pose: every training image
  from sphere_jax.config import CHOICES

  assert set(CHOICES["augment.rgb_noise"]) == set(augment.RGB_NOISE_MODES)  # validated early
  with pytest.raises(ValueError, match="augment.rgb_noise='camera'"):  # never a silent no-noise
    run("camera", True)
