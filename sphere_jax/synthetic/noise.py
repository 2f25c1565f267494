"""Sensor-like depth corruption (the --depth_noise flag): noise that grows with range, holes at
depth discontinuities, grazing angles and dark glossy surfaces, and random dropout blobs.

The axial noise follows the structured-light model of Nguyen et al. (2012), sigma(z) =
1.2 mm + 1.9 mm * (z - 0.4 m)^2; the holes mimic where such sensors lose the pattern.
"""

import cv2
import numpy as np


def corrupt_depth(
  depth: np.ndarray, facing: np.ndarray, dark_glossy: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
  """Returns a noisy copy of a metric depth map (0 = invalid stays invalid).

  Args:
    depth: (H, W) float64 metres, 0 where invalid.
    facing: (H, W) float64 |cos| of the angle between surface normal and viewing ray.
    dark_glossy: (H, W) bool pixels on glass / screens.
    rng: the image's generator.
  """
  valid = depth > 0
  sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2
  noisy = depth + rng.normal(size=depth.shape) * sigma
  # Discontinuities: a neighbour more than 1.5 cm + 2 % of the range away.
  pad = np.pad(depth, 1, mode="edge")
  jump = np.zeros(depth.shape, bool)
  for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
    neighbour = pad[dy : dy + depth.shape[0], dx : dx + depth.shape[1]]
    jump |= np.abs(neighbour - depth) > 0.015 + 0.02 * depth
  jump = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
  holes = jump & (rng.random(depth.shape) < 0.5)
  holes |= facing < rng.uniform(0.08, 0.2)
  holes |= dark_glossy & (rng.random(depth.shape) < 0.35)
  blobs = np.zeros(depth.shape, np.uint8)
  for _ in range(rng.poisson(3)):
    centre = (int(rng.integers(0, depth.shape[1])), int(rng.integers(0, depth.shape[0])))
    axes = (int(rng.integers(2, 18)), int(rng.integers(2, 18)))
    cv2.ellipse(blobs, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
  holes |= blobs.astype(bool)
  holes |= rng.random(depth.shape) < 0.002  # isolated speckle dropouts
  return np.where(valid & ~holes, np.maximum(noisy, 0.0), 0.0)
