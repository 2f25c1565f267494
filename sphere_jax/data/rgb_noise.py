"""The predecessors' image noise for training crops (NumPy/OpenCV; runs in data workers).

`rgb_add_noise` as JiehongLin/VI-Net and Leeiieeo/AG-Pose `utils/data_utils.py` write it (the
two are the same function): HSV saturation and value scaling, then with probability 0.2 each a
sharpen, a motion blur and a Gaussian blur, Gaussian pixel noise, and with probability 0.2 a
second N(0, 7) noise. `augment.augment_train` applies it after the colour jitter, to the images
`config.augment.rgb_noise` names.
"""

from typing import NamedTuple

import cv2
import numpy as np


class RgbNoiseParams(NamedTuple):
  """One draw of the predecessors' `rgb_add_noise`; None leaves a step out."""

  saturation: float  # HSV S factor, U(1.25, 1.45)
  value: float  # HSV V factor, U(1.15, 1.35)
  sharpen: float | None  # centre weight of the 3x3 sharpen kernel (U(9, 12)); p = 0.2
  motion_blur: tuple[int, int] | None  # (angle in whole degrees, length 1..15 px); p = 0.2
  gaussian_blur: tuple[int, float] | None  # (kernel side 3 (p 0.8) or 5, sigma U(0, 1)); p = 0.2
  noise_sigma: int  # Gaussian pixel noise sigma: randint(15), or randint(25) with p = 0.2
  extra_noise: bool  # a second N(0, 7) noise; p = 0.2


EXTRA_NOISE_SIGMA = 7.0


def sample_rgb_noise(rng: np.random.Generator) -> RgbNoiseParams:
  """Draws the decisions of `rgb_add_noise` with the reference's thresholds and ranges.

  The reference draws from NumPy's global state in the order of its steps, the noise fields in
  between; we draw every decision first (same distributions), the fields in `apply_rgb_noise`.
  """
  saturation = 1.25 + 0.2 * rng.random()
  value = 1.15 + 0.2 * rng.random()
  sharpen = 9.0 + 3.0 * rng.random() if rng.random() > 0.8 else None
  motion = None
  if rng.random() > 0.8:
    motion = (int(rng.random() * 360), int(rng.random() * 15) + 1)
  blur = None
  if rng.random() > 0.8:
    blur = (3 if rng.random() > 0.2 else 5, float(rng.random()))
  sigma = int(rng.integers(15)) if rng.random() > 0.2 else int(rng.integers(25))
  return RgbNoiseParams(saturation, value, sharpen, motion, blur, sigma, bool(rng.random() > 0.8))


def linear_motion_blur(image: np.ndarray, angle: int, length: int) -> np.ndarray:
  """The reference's `linear_motion_blur`: a normalised line kernel from the kernel centre."""
  rad = np.deg2rad(angle)
  dx, dy = np.cos(rad), np.sin(rad)
  side = int(max(abs(dx), abs(dy)) * length * 2)
  if side <= 0:
    return image
  kernel = np.zeros((side, side))
  c = side // 2
  cv2.line(kernel, (c, c), (int(dx * length + c), int(dy * length + c)), 1.0)
  total = kernel.sum()
  if total == 0:
    kernel[c, c] = 1.0
  else:
    kernel /= total
  return cv2.filter2D(image, -1, kernel)


def apply_rgb_noise(
  image: np.ndarray, params: RgbNoiseParams, rng: np.random.Generator
) -> np.ndarray:
  """`rgb_add_noise` for given decisions; `rng` draws the noise fields.

  Args:
    image: (H, W, 3) uint8 RGB.
    params: from `sample_rgb_noise`.
    rng: the pixel noise.

  Returns:
    (H, W, 3) uint8.
  """
  # The predecessors pass their RGB array to COLOR_BGR2HSV (and back with HSV2BGR), as here;
  # S and V do not depend on the channel order. Scaled channels are truncated, then clipped.
  hsv = cv2.cvtColor(np.ascontiguousarray(image, np.uint8), cv2.COLOR_BGR2HSV).astype(np.float64)
  hsv[..., 1] = np.minimum(np.floor(hsv[..., 1] * params.saturation), 255)
  hsv[..., 2] = np.minimum(np.floor(hsv[..., 2] * params.value), 255)
  out = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)
  if params.sharpen is not None:
    kernel = -np.ones((3, 3))
    kernel[1, 1] = params.sharpen
    out = cv2.filter2D(out, -1, kernel / kernel.sum())
  if params.motion_blur is not None:
    out = linear_motion_blur(out, *params.motion_blur)
  if params.gaussian_blur is not None:
    side, sigma = params.gaussian_blur
    out = cv2.GaussianBlur(out, (side, side), sigma)
  noisy = out + rng.standard_normal(out.shape) * params.noise_sigma
  out = np.clip(noisy, 0, 255).astype(np.uint8)  # truncates, as the reference's astype
  if params.extra_noise:
    out = out + rng.normal(0.0, EXTRA_NOISE_SIGMA, out.shape)
  return np.clip(out, 0, 255).astype(np.uint8)


def rgb_add_noise(
  image: np.ndarray, colors: np.ndarray, pixel_index: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
  """The predecessors' `rgb_add_noise` on the crop; each point's colour changes as its pixel.

  AG-Pose applies it to the resized crop after the colour jitter (its points carry no
  colour); VI-Net to the full-resolution crop, from which its point colours are then read.
  Here the crop is the resized one (AG-Pose) and every point's colour gets the change its crop
  pixel got, (noised - before) / 255, clipped to [0, 1]: VI-Net's point colours, up to the
  crop's resampling.

  Args:
    image: (S, S, 3) uint8 RGB crop.
    colors: (N, 3) float RGB in [0, 1] of the points.
    pixel_index: (N,) flat indices of the points' pixels in the crop.
    rng: the decisions and the noise.

  Returns:
    (image (S, S, 3) uint8, colors (N, 3) float32 in [0, 1]).
  """
  noised = apply_rgb_noise(image, sample_rgb_noise(rng), rng)
  flat = lambda x: x.reshape(-1, 3).astype(np.float32)
  change = (flat(noised) - flat(image))[np.asarray(pixel_index, np.int64)] / 255.0
  return noised, np.clip(colors + change, 0.0, 1.0).astype(np.float32)
