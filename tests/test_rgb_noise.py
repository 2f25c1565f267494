"""Tests of data.rgb_noise against the predecessors' `rgb_add_noise`, step by step and in
distribution, and of how the point colours follow their pixels."""

import cv2
import numpy as np
import pytest

from sphere_jax.data import rgb_noise


def reference_rgb_noise(img, p, rng):
  """JiehongLin/VI-Net `utils/data_utils.py` `rgb_add_noise` (AG-Pose's is the same), written
  out step by step from the reference with its decisions given as `p` and `rng` for the fields:
  uint16 HSV channels scaled in place (NumPy's unsafe cast truncates), clipped; the kernels;
  noise through float64 then `astype(uint8)`."""
  hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(np.uint16)
  hsv[:, :, 1] = hsv[:, :, 1] * p.saturation
  hsv[:, :, 2] = hsv[:, :, 2] * p.value
  hsv[:, :, 1] = np.clip(hsv[:, :, 1], 0, 255)
  hsv[:, :, 2] = np.clip(hsv[:, :, 2], 0, 255)
  img = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)
  if p.sharpen is not None:
    kernel = -np.ones((3, 3))
    kernel[1, 1] = p.sharpen
    kernel /= kernel.sum()
    img = cv2.filter2D(img, -1, kernel)
  if p.motion_blur is not None:
    angle, length = p.motion_blur
    rad = np.deg2rad(angle)
    dx, dy = np.cos(rad), np.sin(rad)
    a = int(max(list(map(abs, (dx, dy)))) * length * 2)
    if a > 0:
      kern = np.zeros((a, a))
      cx, cy = a // 2, a // 2
      dx, dy = list(map(int, (dx * length + cx, dy * length + cy)))
      cv2.line(kern, (cx, cy), (dx, dy), 1.0)
      if kern.sum() == 0:
        kern[cx, cy] = 1.0
      else:
        kern /= kern.sum()
      img = cv2.filter2D(img, -1, kern)
  if p.gaussian_blur is not None:
    side, sigma = p.gaussian_blur
    img = cv2.GaussianBlur(img, (side, side), sigma)
  img = np.clip(img + rng.standard_normal(img.shape) * p.noise_sigma, 0, 255).astype("uint8")
  if p.extra_noise:
    img = img + rng.normal(loc=0.0, scale=7.0, size=img.shape)
  return np.clip(img, 0, 255).astype(np.uint8)


def _image(seed, side=24):
  return np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8)


@pytest.mark.parametrize("seed", range(6))
def test_apply_rgb_noise_matches_the_reference_steps(seed):
  rng = np.random.default_rng(seed)
  p = rgb_noise.sample_rgb_noise(rng)
  if seed < 3:  # every optional step on at least once, both blur kernels, both noises
    p = p._replace(
      sharpen=9.0 + seed,
      motion_blur=(int(rng.integers(360)), int(rng.integers(1, 16))),
      gaussian_blur=(3 if seed % 2 else 5, 0.7),
      noise_sigma=seed * 9,
      extra_noise=seed != 1,
    )
  img = _image(seed)
  got = rgb_noise.apply_rgb_noise(img, p, np.random.default_rng(100 + seed))
  want = reference_rgb_noise(img.copy(), p, np.random.default_rng(100 + seed))
  np.testing.assert_array_equal(got, want)


def test_sample_rgb_noise_matches_the_reference_distributions():
  rng = np.random.default_rng(0)
  draws = [rgb_noise.sample_rgb_noise(rng) for _ in range(4000)]
  freq = lambda f: np.mean([f(d) for d in draws])
  # Each optional step with p = 0.2 (rand() > 0.8); binomial sd at n = 4000 is 0.0063.
  for f in (
    lambda d: d.sharpen is not None,
    lambda d: d.motion_blur is not None,
    lambda d: d.gaussian_blur is not None,
    lambda d: d.extra_noise,
  ):
    assert abs(freq(f) - 0.2) < 0.03
  blurs = [d.gaussian_blur for d in draws if d.gaussian_blur is not None]
  assert abs(np.mean([b[0] == 5 for b in blurs]) - 0.2) < 0.07  # 5x5 when rand() <= 0.2
  assert all(0 <= b[1] < 1 for b in blurs)
  sigma = np.array([d.noise_sigma for d in draws])
  # randint(15) w.p. 0.8, randint(25) w.p. 0.2: mean 0.8 * 7 + 0.2 * 12 = 8, P(>= 15) = 0.08.
  assert sigma.min() == 0 and sigma.max() == 24
  assert abs(sigma.mean() - 8.0) < 0.4 and abs(np.mean(sigma >= 15) - 0.08) < 0.02
  sat, val = np.array([d.saturation for d in draws]), np.array([d.value for d in draws])
  assert 1.25 <= sat.min() and sat.max() <= 1.45 and abs(sat.mean() - 1.35) < 0.005
  assert 1.15 <= val.min() and val.max() <= 1.35 and abs(val.mean() - 1.25) < 0.005
  motion = np.array([d.motion_blur for d in draws if d.motion_blur is not None])
  assert motion[:, 0].min() >= 0 and motion[:, 0].max() <= 359
  assert motion[:, 1].min() == 1 and motion[:, 1].max() == 15


def test_rgb_noise_hsv_step_scales_value_and_pixel_noise_has_its_sigma():
  plain = rgb_noise.RgbNoiseParams(1.0, 1.3, None, None, None, 0, False)
  img = _image(1, 32)
  out = rgb_noise.apply_rgb_noise(img, plain, np.random.default_rng(0))
  # V = max channel, scaled and truncated, clipped at 255 (float64 oracle); +-1: HSV rounding.
  want_v = np.minimum(np.floor(img.max(-1).astype(np.float64) * 1.3), 255)
  assert np.abs(out.max(-1).astype(np.float64) - want_v).max() <= 1
  # Pixel noise on mid-grey (S = 0: the HSV step leaves it): floor(128 + 10 z).
  grey = np.full((128, 128, 3), 128, np.uint8)
  noisy = rgb_noise.RgbNoiseParams(1.3, 1.0, None, None, None, 10, False)
  d = rgb_noise.apply_rgb_noise(grey, noisy, np.random.default_rng(1)).astype(np.float64) - 128
  assert abs(d.std() - np.sqrt(100 + 1 / 12)) < 0.15 and abs(d.mean() + 0.5) < 0.15


def test_rgb_add_noise_moves_point_colours_with_their_pixels():
  img = _image(2, 16)
  rng = np.random.default_rng(0)
  pix = rng.integers(0, 16 * 16, 300)
  colors = img.reshape(-1, 3)[pix].astype(np.float32) / 255.0  # points coloured by their pixel
  colors[:100] = rng.random((100, 3))  # and some that are not
  out_img, out_rgb = rgb_noise.rgb_add_noise(img, colors, pix, np.random.default_rng(5))
  r = np.random.default_rng(5)
  want_img = rgb_noise.apply_rgb_noise(img, rgb_noise.sample_rgb_noise(r), r)
  np.testing.assert_array_equal(out_img, want_img)
  # A point coloured by its pixel ends with the noised pixel's colour (VI-Net's point colours).
  np.testing.assert_allclose(out_rgb[100:], want_img.reshape(-1, 3)[pix[100:]] / 255.0, atol=1e-6)
  change = (want_img.astype(np.float64) - img).reshape(-1, 3)[pix[:100]] / 255.0
  np.testing.assert_allclose(out_rgb[:100], np.clip(colors[:100] + change, 0, 1), atol=1e-6)
