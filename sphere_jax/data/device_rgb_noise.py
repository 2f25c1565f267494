"""The predecessors' image noise on the accelerator: one crop, pure jnp; the caller vmaps.

The device twin of `rgb_noise.py` (JiehongLin/VI-Net and Leeiieeo/AG-Pose
`utils/data_utils.py` `rgb_add_noise`): the same decisions with the same distributions
(`draw`), then the same steps on a crop held as float32 whole levels 0..255, each step rounded
and saturated where OpenCV's 8-bit function rounds, so that at fixed parameters it equals the
host op to the tolerances tests/test_device_rgb_noise.py states (each step within one level, on
a small fraction of the pixels):

- HSV scaling: OpenCV's 8-bit BGR -> HSV conversion written out (H in 2-degree steps, S from
  its fixed-point division table: equal on all 2^24 colours, checked once; the tests check
  2^18), the reference's floor(S * f), floor(V * f), and the 8-bit HSV -> BGR conversion
  (float32, truncated as OpenCV 5 does).
  dm-pix's float HSV would skip the 8-bit quantisation, which is part of the reference op.
- sharpen and motion blur: `cv2.filter2D` (a correlation, anchor at the kernel centre, border
  BORDER_REFLECT_101, rounded). The motion kernel is `cv2.line` from the kernel centre: its
  pixels come from a NumPy port of OpenCV's line clipping and 8-connected iterator
  (`motion_offsets`, equal to cv2.line for every angle and length the draw can give), and the
  blur is the mean of those <= 16 shifted copies of the crop, not a 31 x 31 convolution.
- Gaussian blur: OpenCV's (and dm-pix's) separable kernel as 5 taps per axis on the reflect-101
  padded crop (`gaussian_blur` says why not dm-pix's convolution).
- pixel noise: jax.random normal fields, truncated to uint8 as the reference's `astype` does.

The decisions are drawn from the example's key, not from NumPy: the same distributions as
`rgb_noise.sample_rgb_noise`, other numbers.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

EXTRA_NOISE_SIGMA = 7.0  # rgb_noise.EXTRA_NOISE_SIGMA
MAX_ANGLE, MAX_LENGTH = 360, 15  # the draw: angle int(U * 360), length int(U * 15) + 1
MOTION_PAD = MAX_LENGTH  # the farthest line pixel from the anchor
MOTION_POINTS = MAX_LENGTH + 1  # Bresenham points of a line of <= 15 steps on its long axis

# OpenCV's 8-bit RGB -> HSV (imgproc color_hsv): hsv_shift 12, sdiv_table[v] =
# round((255 << 12) / v), hdiv_table180[d] = round((180 << 12) / (6 d)).
_HSV_SHIFT = 12
_LEVELS = np.arange(256, dtype=np.float64)
with np.errstate(divide="ignore"):
  _SDIV = np.where(_LEVELS > 0, np.rint((255 << _HSV_SHIFT) / _LEVELS), 0).astype(np.int32)
  _HDIV = np.where(_LEVELS > 0, np.rint((180 << _HSV_SHIFT) / (6 * _LEVELS)), 0).astype(np.int32)
# HSV -> RGB: which of (v, p, q, t) each of (b, g, r) takes, per sixth of the hue circle.
_SECTORS = np.array([[1, 3, 0], [1, 0, 2], [3, 0, 1], [0, 2, 1], [0, 1, 3], [2, 1, 0]], np.int32)


class NoiseDraw(NamedTuple):
  """One example's decisions of `rgb_add_noise` (rgb_noise.RgbNoiseParams, as arrays)."""

  saturation: jax.Array  # () HSV S factor, U(1.25, 1.45)
  value: jax.Array  # () HSV V factor, U(1.15, 1.35)
  sharpen_on: jax.Array  # () bool, p = 0.2
  sharpen: jax.Array  # () centre weight of the 3 x 3 sharpen kernel, U(9, 12)
  motion_on: jax.Array  # () bool, p = 0.2
  angle: jax.Array  # () int32 whole degrees in [0, 360)
  length: jax.Array  # () int32 in [1, 15]
  blur_on: jax.Array  # () bool, p = 0.2
  blur_five: jax.Array  # () bool: side 5 (p = 0.2), else 3
  blur_sigma: jax.Array  # () U(0, 1)
  noise_sigma: jax.Array  # () randint(15), or randint(25) with p = 0.2
  extra_noise: jax.Array  # () bool: a second N(0, 7), p = 0.2


def draw(key: jax.Array) -> NoiseDraw:
  """The decisions of one `rgb_add_noise`, with the reference's thresholds and ranges."""
  u = jax.random.uniform(key, (13,))
  as_int = lambda x: jnp.floor(x).astype(jnp.int32)
  return NoiseDraw(
    saturation=1.25 + 0.2 * u[0],
    value=1.15 + 0.2 * u[1],
    sharpen_on=u[2] > 0.8,
    sharpen=9.0 + 3.0 * u[3],
    motion_on=u[4] > 0.8,
    angle=as_int(u[5] * MAX_ANGLE),
    length=as_int(u[6] * MAX_LENGTH) + 1,
    blur_on=u[7] > 0.8,
    blur_five=~(u[8] > 0.2),
    blur_sigma=u[9],
    noise_sigma=jnp.floor(u[11] * jnp.where(u[10] > 0.2, 15.0, 25.0)),
    extra_noise=u[12] > 0.8,
  )


def rgb_to_hsv8(levels: jax.Array) -> jax.Array:
  """OpenCV COLOR_BGR2HSV on 8-bit levels, channel 0 read as blue (as the reference calls it).

  Args:
    levels: (..., 3) whole levels 0..255 (any dtype).

  Returns:
    (..., 3) int32 (H in [0, 180], S, V in [0, 255]).
  """
  x = levels.astype(jnp.int32)
  b, g, r = x[..., 0], x[..., 1], x[..., 2]
  v = jnp.maximum(jnp.maximum(b, g), r)
  diff = v - jnp.minimum(jnp.minimum(b, g), r)
  half = 1 << (_HSV_SHIFT - 1)
  s = (diff * jnp.asarray(_SDIV)[v] + half) >> _HSV_SHIFT
  h = jnp.where(v == r, g - b, jnp.where(v == g, b - r + 2 * diff, r - g + 4 * diff))
  h = (h * jnp.asarray(_HDIV)[diff] + half) >> _HSV_SHIFT
  return jnp.stack([jnp.where(h < 0, h + 180, h), s, v], axis=-1)


def hsv8_to_rgb(hsv: jax.Array) -> jax.Array:
  """OpenCV COLOR_HSV2BGR on 8-bit HSV: (..., 3) int H, S, V -> (..., 3) float32 levels."""
  f32 = jnp.float32
  h = hsv[..., 0].astype(f32) * f32(6.0 / 180.0)
  s = hsv[..., 1].astype(f32) * f32(1.0 / 255.0)
  v = hsv[..., 2].astype(f32) * f32(1.0 / 255.0)
  h = jnp.where(h >= 6.0, h - 6.0, h)
  sector = jnp.floor(h)
  f = h - sector
  table = (v, v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f)))
  sector = sector.astype(jnp.int32)
  # Elementwise selects, not a gather: XLA:CPU gathers per pixel run ~4x slower.
  out = jnp.stack(
    [jnp.select([sector == k for k in range(6)], [table[i] for i in _SECTORS[:, c]])
     for c in range(3)], axis=-1,
  )  # fmt: skip
  out = jnp.where((s == 0)[..., None], v[..., None], out)
  return jnp.clip(jnp.trunc(out * f32(255.0)), 0.0, 255.0)  # OpenCV 5 truncates here


def scale_saturation_value(levels: jax.Array, saturation, value) -> jax.Array:
  """The reference's HSV step: S <- min(floor(S f_s), 255), V <- min(floor(V f_v), 255)."""
  hsv = rgb_to_hsv8(levels)
  s = jnp.minimum(jnp.floor(hsv[..., 1] * saturation), 255.0).astype(jnp.int32)
  v = jnp.minimum(jnp.floor(hsv[..., 2] * value), 255.0).astype(jnp.int32)
  return hsv8_to_rgb(jnp.stack([hsv[..., 0], s, v], axis=-1))


def _saturate(x: jax.Array) -> jax.Array:
  """OpenCV's saturate_cast<uchar> of a float result: round half to even, clip."""
  return jnp.clip(jnp.round(x), 0.0, 255.0)


def _shifted(padded: jax.Array, pad: int, dy, dx, height: int, width: int) -> jax.Array:
  return jax.lax.dynamic_slice(padded, (pad + dy, pad + dx, 0), (height, width, 3))


def sharpen(levels: jax.Array, centre) -> jax.Array:
  """filter2D with the reference's kernel: -1 around, `centre` in the middle, / (centre - 8)."""
  h, w, _ = levels.shape
  padded = jnp.pad(levels, ((1, 1), (1, 1), (0, 0)), mode="reflect")  # BORDER_REFLECT_101
  around = sum(
    _shifted(padded, 1, dy, dx, h, w) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx
  )
  return _saturate((centre * levels - around) / (centre - 8.0))


@functools.cache
def motion_offsets() -> tuple[np.ndarray, np.ndarray]:
  """(offsets (360 * 15, 16, 2) int32 (dy, dx), weights (360 * 15, 16) float32) per draw.

  Row angle * 15 + length - 1 holds the pixels of the reference's `linear_motion_blur` kernel
  relative to its anchor, weight 1 / count each (0 for unused slots): side =
  int(max(|cos|, |sin|) * length * 2), a line from (c, c), c = side // 2, to
  (int(cos * length + c), int(sin * length + c)), clipped to the side x side kernel.
  """
  offsets = np.zeros((MAX_ANGLE * MAX_LENGTH, MOTION_POINTS, 2), np.int32)
  weights = np.zeros((MAX_ANGLE * MAX_LENGTH, MOTION_POINTS), np.float32)
  for angle in range(MAX_ANGLE):
    rad = np.deg2rad(angle)
    dx, dy = np.cos(rad), np.sin(rad)
    for length in range(1, MAX_LENGTH + 1):
      row = angle * MAX_LENGTH + length - 1
      side = int(max(abs(dx), abs(dy)) * length * 2)
      c = side // 2
      end = (int(dx * length + c), int(dy * length + c))
      points = _line_points(side, c, c, *end) if side > 0 else []
      points = points or [(c, c)]  # the reference's empty kernel: the identity
      assert len(points) <= MOTION_POINTS, (angle, length)
      for k, (x, y) in enumerate(points):
        offsets[row, k] = (y - c, x - c)
        weights[row, k] = 1.0 / len(points)
  return offsets, weights


def _line_points(side: int, x1: int, y1: int, x2: int, y2: int) -> list[tuple[int, int]]:
  """The pixels cv2.line (thickness 1, LINE_8) sets in a side x side image (OpenCV drawing.cpp:
  clipLine, then LineIterator with leftToRight), as (x, y); the start lies inside."""
  if not (0 <= x2 < side and 0 <= y2 < side):
    last = side - 1
    code = (x2 < 0) + (x2 > last) * 2 + (y2 < 0) * 4 + (y2 > last) * 8
    if code & 12:
      a = 0 if code < 8 else last
      x2 += int((a - y2) * (x2 - x1) / (y2 - y1))
      y2 = a
      code = (x2 < 0) + (x2 > last) * 2
    if code:
      a = 0 if code == 1 else last
      y2 += int((a - x2) * (y2 - y1) / (x2 - x1))
      x2 = a
  dx, dy = x2 - x1, y2 - y1
  if dx < 0:  # leftToRight: iterate from the left end
    dx, dy, x1, y1 = -dx, -dy, x2, y2
  step_y = -1 if dy < 0 else 1
  dy = abs(dy)
  vertical = dy > dx
  if vertical:
    dx, dy = dy, dx
  err, points, x, y = dx - 2 * dy, [], x1, y1
  for _ in range(dx + 1):
    points.append((x, y))
    minor = err < 0
    err += -2 * dy + (2 * dx if minor else 0)
    if vertical:
      x, y = x + (1 if minor else 0), y + step_y
    else:
      x, y = x + 1, y + (step_y if minor else 0)
  return points


def motion_blur(levels: jax.Array, angle, length) -> jax.Array:
  """The reference's `linear_motion_blur` (filter2D with its line kernel), rounded."""
  table_offsets, table_weights = motion_offsets()
  row = angle * MAX_LENGTH + length - 1
  offsets, weights = jnp.asarray(table_offsets)[row], jnp.asarray(table_weights)[row]
  h, w, _ = levels.shape
  padded = jnp.pad(levels, ((MOTION_PAD,) * 2, (MOTION_PAD,) * 2, (0, 0)), mode="reflect")
  total = sum(
    weights[k] * _shifted(padded, MOTION_PAD, offsets[k, 0], offsets[k, 1], h, w)
    for k in range(MOTION_POINTS)
  )
  return _saturate(total)


def gaussian_blur(levels: jax.Array, five, sigma) -> jax.Array:
  """cv2.GaussianBlur(side 5 if `five` else 3, sigma) of 8-bit levels, rounded.

  OpenCV's kernel (getGaussianKernel): exp(-x^2 / (2 sigma^2)), x = -r..r, normalised, applied
  along rows then columns; sigma 0 reads as 0.3 ((side - 1) / 2 - 1) + 0.8 (OpenCV then uses
  its binomial table, which this does not: a draw of exactly 0 has probability 2^-23). One
  5-tap pass serves both sides (side 3: zero outer taps). Not dm-pix's `gaussian_blur`: its
  depthwise convolution ran 40 ms per 224 x 224 crop on XLA:CPU, these taps a fraction of it.
  """
  side = jnp.where(five, 5.0, 3.0)
  sigma = jnp.where(sigma > 0, sigma, 0.3 * ((side - 1) * 0.5 - 1) + 0.8)
  x = jnp.arange(-2.0, 3.0)
  taps = jnp.where(jnp.abs(x) <= (side - 1) / 2, jnp.exp(-(x**2) / (2 * sigma**2)), 0.0)
  taps = taps / jnp.sum(taps)
  h, w, _ = levels.shape
  padded = jnp.pad(levels, ((2, 2), (2, 2), (0, 0)), mode="reflect")  # BORDER_REFLECT_101
  rows = sum(taps[k] * padded[:, k : k + w] for k in range(5))
  return _saturate(sum(taps[k] * rows[k : k + h] for k in range(5)))


def apply(levels: jax.Array, params: NoiseDraw, key: jax.Array) -> jax.Array:
  """`rgb_noise.apply_rgb_noise` for one draw; `key` draws the noise fields.

  Args:
    levels: (S, S, 3) float32 whole levels 0..255 of the RGB crop.
    params: from `draw`.
    key: the pixel noise.

  Returns:
    (S, S, 3) float32 whole levels 0..255.
  """
  out = scale_saturation_value(levels, params.saturation, params.value)
  out = jnp.where(params.sharpen_on, sharpen(out, params.sharpen), out)
  out = jnp.where(params.motion_on, motion_blur(out, params.angle, params.length), out)
  out = jnp.where(params.blur_on, gaussian_blur(out, params.blur_five, params.blur_sigma), out)
  k_noise, k_extra = jax.random.split(key)
  noise = jax.random.normal(k_noise, out.shape) * params.noise_sigma
  out = jnp.floor(jnp.clip(out + noise, 0.0, 255.0))  # the reference's astype(uint8)
  extra = jax.random.normal(k_extra, out.shape) * EXTRA_NOISE_SIGMA
  return jnp.where(params.extra_noise, jnp.floor(jnp.clip(out + extra, 0.0, 255.0)), out)


def rgb_add_noise(levels: jax.Array, colors: jax.Array, pixel_index: jax.Array, key: jax.Array):
  """`rgb_noise.rgb_add_noise` on one crop; each point's colour changes as its pixel did.

  Args:
    levels: (S, S, 3) float32 whole levels 0..255 of the RGB crop.
    colors: (N, 3) float32 RGB in [0, 1] of the points.
    pixel_index: (N,) int flat indices of the points' pixels in the crop.
    key: the decisions and the noise.

  Returns:
    (levels (S, S, 3) float32 whole levels, colors (N, 3) float32 in [0, 1]).
  """
  k_draw, k_fields = jax.random.split(key)
  noised = apply(levels, draw(k_draw), k_fields)
  change = (noised - levels).reshape(-1, 3)[pixel_index] / 255.0
  return noised, jnp.clip(colors + change, 0.0, 1.0)
