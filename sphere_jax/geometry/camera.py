"""The pinhole camera of every dataset: pixels back-projected to camera-frame points, once.

OpenCV's convention, which the NOCS loaders use: pixel (row v, column u) has its centre at image
coordinates (u, v); a camera-frame point (x, y, z) projects to u = fx x / z + cx,
v = fy y / z + cy; a pixel at depth z back-projects to

    x = (u - cx) z / fx,   y = (v - cy) z / fy,   z = z        (x right, y down, z forward).

The training sampler (`data/sample.py`), the label tool (`data/prepare.py`, the CAMERA points
Umeyama aligns to the NOCS map) and the synthetic renderer's rays (`synthetic/raster.py`,
`synthetic/hard.py`) all call `backproject`, so fx and fy, or u and v, cannot be swapped in one
of them alone. NumPy float64 (like `geometry.rotations`): host-side data code, one image at a
time, in the workers.
"""

import numpy as np


def backproject(rows, cols, depth, intrinsics) -> np.ndarray:
  """Camera-frame points (..., 3) float64 of pixels at depths (metres, or 1 for rays).

  Args:
    rows: (...) pixel rows v.
    cols: (...) pixel columns u, the same shape.
    depth: (...) z of each pixel (broadcast against rows).
    intrinsics: (fx, fy, cx, cy) in pixels.
  """
  fx, fy, cx, cy = (float(c) for c in np.asarray(intrinsics, np.float64).reshape(4))
  z = np.asarray(depth, np.float64)
  u, v = np.asarray(cols, np.float64), np.asarray(rows, np.float64)
  z = np.broadcast_to(z, np.broadcast_shapes(z.shape, u.shape))
  return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1)
