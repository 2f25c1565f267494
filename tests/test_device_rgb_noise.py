"""Tests of data.device_rgb_noise against OpenCV and the host op (data.rgb_noise), step by step
at fixed parameters on real crops of the synthetic set, and in distribution.

Oracles: OpenCV itself (cvtColor, filter2D, cv2.line, GaussianBlur) and `rgb_noise`'s NumPy
draws. Tolerances, per step, on 8-bit levels: the HSV conversion exact (BGR -> HSV) or within
one level on < 0.2% of the values (HSV -> BGR: XLA and OpenCV round one float32 product
differently); the motion kernel exact; each filter within one level (OpenCV's fixed-point
Gaussian and its rounding of ties); the four steps together within 3 levels, 0.2 on average.
"""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from sphere_jax.data import device_rgb_noise as dn
from sphere_jax.data import rgb_noise
from sphere_jax.data import sample as sample_lib
from sphere_jax.data.formats import nocs
from sphere_jax.synthetic.dataset import generate

# Two-sample tests pass at p above this (their seeds are fixed, so the outcome is too).
P_MIN = 1e-3


@pytest.fixture(scope="module")
def crops(tmp_path_factory):
  """Real 64 x 64 training crops of the synthetic set (uint8 RGB)."""
  root = tmp_path_factory.mktemp("syn")
  generate(str(root), 3, 0, seed=5, workers=1)
  source = nocs.NocsTrainSource(str(root), "camera")
  out = []
  for i in range(len(source)):
    record = source[i]
    sample = record and sample_lib.sample_instance(record, 64, 64, np.random.default_rng(i))
    if sample is not None:
      out.append(sample.image)
  assert len(out) >= 3
  return out[:4]


def _differ(host: np.ndarray, device) -> np.ndarray:
  return np.abs(host.astype(np.int64) - np.asarray(device).astype(np.int64))


def test_hsv_conversions_are_opencvs_8bit_ones():
  rng = np.random.default_rng(0)
  colours = rng.integers(0, 256, (512, 512, 3), dtype=np.uint8)
  colours[0, :256] = np.arange(256)[:, None]  # greys: S = 0, H undefined
  got = np.asarray(dn.rgb_to_hsv8(jnp.asarray(colours)))
  np.testing.assert_array_equal(got, cv2.cvtColor(colours, cv2.COLOR_BGR2HSV))
  hsv = np.stack(
    [rng.integers(0, 181, (512, 512)), rng.integers(0, 256, (512, 512)),
     rng.integers(0, 256, (512, 512))], axis=-1,
  ).astype(np.uint8)  # fmt: skip
  d = _differ(cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR), dn.hsv8_to_rgb(jnp.asarray(hsv)))
  assert d.max() <= 1 and np.mean(d > 0) < 2e-3


def test_hsv_step_equals_the_host_op(crops):
  params = rgb_noise.RgbNoiseParams(1.31, 1.27, None, None, None, 0, False)
  for image in crops:
    host = rgb_noise.apply_rgb_noise(image, params, np.random.default_rng(0))
    d = _differ(host, dn.scale_saturation_value(jnp.asarray(image, jnp.float32), 1.31, 1.27))
    assert d.max() <= 1 and np.mean(d > 0) < 2e-3


def test_motion_kernels_are_cv2_lines_for_every_draw():
  offsets, weights = dn.motion_offsets()
  for angle in range(360):
    rad = np.deg2rad(angle)
    dx, dy = np.cos(rad), np.sin(rad)
    for length in range(1, 16):
      side = int(max(abs(dx), abs(dy)) * length * 2)
      c = side // 2
      kernel = np.zeros((side, side))
      cv2.line(kernel, (c, c), (int(dx * length + c), int(dy * length + c)), 1.0)
      kernel /= kernel.sum()
      row = angle * 15 + length - 1
      mine = np.zeros((side, side))
      used = weights[row] > 0
      np.add.at(mine, (offsets[row, used, 0] + c, offsets[row, used, 1] + c), weights[row, used])
      np.testing.assert_allclose(mine, kernel, atol=1e-7, err_msg=f"angle {angle} length {length}")


@pytest.mark.parametrize(
  "step",
  ["sharpen 9.0", "sharpen 11.7", "motion 0 15", "motion 33 7", "motion 200 12", "motion 271 4",
   "gauss 3 0.5", "gauss 5 0.9", "gauss 5 0.2"],
)  # fmt: skip
def test_filters_equal_opencv_on_real_crops(crops, step):
  name, *args = step.split()
  for image in crops:
    levels = jnp.asarray(image, jnp.float32)
    if name == "sharpen":
      kernel = -np.ones((3, 3))
      kernel[1, 1] = float(args[0])
      want, got = cv2.filter2D(image, -1, kernel / kernel.sum()), dn.sharpen(levels, float(args[0]))
    elif name == "motion":
      angle, length = int(args[0]), int(args[1])
      want = rgb_noise.linear_motion_blur(image, angle, length)
      got = dn.motion_blur(levels, angle, length)
    else:
      side, sigma = int(args[0]), float(args[1])
      want = cv2.GaussianBlur(image, (side, side), sigma)
      got = dn.gaussian_blur(levels, side == 5, sigma)
    d = _differ(want, got)
    assert d.max() <= 1 and np.mean(d > 0) < 0.06, (step, d.max(), np.mean(d > 0))


def test_whole_op_without_pixel_noise_equals_the_host_op(crops):
  params = rgb_noise.RgbNoiseParams(1.4, 1.2, 10.0, (45, 6), (5, 0.7), 0, False)
  draw = dn.NoiseDraw(*map(jnp.asarray, (1.4, 1.2, True, 10.0, True, 45, 6, True, True, 0.7,
                                         0.0, False)))  # fmt: skip
  for image in crops:
    host = rgb_noise.apply_rgb_noise(image, params, np.random.default_rng(0))
    d = _differ(host, dn.apply(jnp.asarray(image, jnp.float32), draw, jax.random.key(0)))
    # each of four rounded steps may move a level by one (ties of the motion mean, OpenCV's
    # fixed-point Gaussian), and the next step carries it on: ~11% of the values move
    assert d.max() <= 3 and d.mean() < 0.2


def test_draws_have_the_host_distributions():
  n = 4000
  device = jax.vmap(dn.draw)(jax.random.split(jax.random.key(1), n))
  rng = np.random.default_rng(1)
  host = [rgb_noise.sample_rgb_noise(rng) for _ in range(n)]
  # continuous factors: Kolmogorov-Smirnov
  for name in ("saturation", "value"):
    p = stats.ks_2samp(np.asarray(getattr(device, name)), [getattr(h, name) for h in host]).pvalue
    assert p > P_MIN, name
  on = np.asarray(device.sharpen_on)
  p = stats.ks_2samp(np.asarray(device.sharpen)[on], [h.sharpen for h in host if h.sharpen])
  assert p.pvalue > P_MIN

  # the discrete decisions: chi-square on the two samples' counts
  def counts(values, bins):
    return np.histogram(np.asarray(values, np.float64), bins=bins)[0]

  def same(device_values, host_values, bins):
    table = np.stack([counts(device_values, bins), counts(host_values, bins)])
    table = table[:, table.sum(axis=0) > 0]
    assert stats.chi2_contingency(table).pvalue > P_MIN

  motion = np.asarray(device.motion_on)
  same(motion, [h.motion_blur is not None for h in host], [-0.5, 0.5, 1.5])
  same(np.asarray(device.angle)[motion], [h.motion_blur[0] for h in host if h.motion_blur],
       np.arange(0, 361, 30))  # fmt: skip
  same(np.asarray(device.length)[motion], [h.motion_blur[1] for h in host if h.motion_blur],
       np.arange(0.5, 16.5))  # fmt: skip
  blur = np.asarray(device.blur_on)
  sides = np.where(np.asarray(device.blur_five), 5, 3)[blur]
  same(sides, [h.gaussian_blur[0] for h in host if h.gaussian_blur], [2, 4, 6])
  same(np.asarray(device.noise_sigma), [h.noise_sigma for h in host], np.arange(-0.5, 25.5))
  same(np.asarray(device.extra_noise), [h.extra_noise for h in host], [-0.5, 0.5, 1.5])


def test_per_image_statistics_of_the_whole_op_match_the_host(crops):
  """Mean, standard deviation and high-frequency energy (the blurs) of the noised crop over
  many draws, device against host, on one real crop."""
  image, n = crops[0], 200
  keys = jax.random.split(jax.random.key(2), n)
  levels = jnp.asarray(image, jnp.float32)
  index = jnp.arange(8)
  device = np.asarray(
    jax.vmap(lambda k: dn.rgb_add_noise(levels, jnp.zeros((8, 3)), index, k)[0])(keys)
  )
  rng = np.random.default_rng(2)
  host = np.stack([rgb_noise.apply_rgb_noise(image, rgb_noise.sample_rgb_noise(rng), rng)
                   for _ in range(n)]).astype(np.float32)  # fmt: skip

  def statistics(x):
    lap = np.abs(np.diff(x, 2, axis=1)).mean(axis=(1, 2, 3))
    return {"mean": x.mean(axis=(1, 2, 3)), "std": x.std(axis=(1, 2, 3)), "laplacian": lap}

  for (name, a), b in zip(statistics(device).items(), statistics(host).values()):
    assert stats.ks_2samp(a, b).pvalue > P_MIN, name


def test_point_colours_follow_their_pixels(crops):
  image = jnp.asarray(crops[1], jnp.float32)
  index = jnp.array([0, 5, 64 * 64 - 1, 100])
  colors = jnp.full((4, 3), 0.5)
  noised, out = dn.rgb_add_noise(image, colors, index, jax.random.key(3))
  change = (np.asarray(noised) - np.asarray(image)).reshape(-1, 3)[np.asarray(index)] / 255.0
  np.testing.assert_allclose(np.asarray(out), np.clip(0.5 + change, 0, 1), atol=1e-6)
  assert np.all(np.asarray(noised) == np.floor(np.asarray(noised)))  # whole levels
