"""Vectorised NumPy triangle rasteriser with a z-buffer, in the OpenCV pinhole camera frame.

Pixel (row v, column u) has its centre at image coordinates (u, v), so a camera-frame point
(x, y, z) projects to u = fx x / z + cx, v = fy y / z + cy and a pixel back-projects to
z * ((u - cx) / fx, (v - cy) / fy, 1): exactly the NOCS loaders' convention.

Every (triangle, row of its screen box) pair yields the interval of covered columns, and every
covered (triangle, pixel) pair is evaluated in one array pass: edge functions give screen-space
barycentrics w (inside iff all w >= -eps, inclusive so shared edges leave no holes), and the
depth is exact for a planar triangle because 1/z is affine in screen space:
1/z = sum_k w_k / z_k. The nearest candidate per pixel wins (np.minimum.at).
"""

import functools
from typing import NamedTuple

import numpy as np

from sphere_jax.geometry import camera as geometry_camera

_EPS = 1e-7  # barycentric tolerance: a hair of overlap along shared edges instead of cracks
_NEAR = 0.01  # metres; triangles with a vertex nearer than this are dropped


class Camera(NamedTuple):
  fx: float
  fy: float
  cx: float
  cy: float
  height: int
  width: int


CAMERA25 = Camera(577.5, 577.5, 319.5, 239.5, 480, 640)


class Raster(NamedTuple):
  face: np.ndarray  # (H * W,) int64 index of the visible triangle, -1 where none
  depth: np.ndarray  # (H * W,) float64 z of the visible surface, inf where none


@functools.lru_cache(maxsize=4)
def pixel_rays(camera: Camera, dtype=np.float64) -> np.ndarray:
  """(H * W, 3) read-only rays ((u - cx) / fx, (v - cy) / fy, 1), row-major; z = 1 so that a
  depth z gives the camera-frame point z * ray."""
  v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
  k = (camera.fx, camera.fy, camera.cx, camera.cy)
  rays = geometry_camera.backproject(v, u, 1.0, k).reshape(-1, 3).astype(dtype)
  rays.setflags(write=False)
  return rays


def _edge_coefficients(u: np.ndarray, v: np.ndarray):
  """Per-triangle (a, b, c), each (T, 3): barycentric w_k(col, row) = a_k col + b_k row + c_k."""
  u0, u1, u2 = u.T
  v0, v1, v2 = v.T
  area = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)
  a = np.stack([v1 - v2, v2 - v0, v0 - v1], 1)
  b = np.stack([u2 - u1, u0 - u2, u1 - u0], 1)
  c = np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], 1)
  return a / area[:, None], b / area[:, None], c / area[:, None], area


def _project(triangles: np.ndarray, camera: Camera):
  z = triangles[..., 2]
  u = camera.fx * triangles[..., 0] / z + camera.cx
  v = camera.fy * triangles[..., 1] / z + camera.cy
  return u, v, z


def rasterize(
  triangles: np.ndarray, camera: Camera, cull_backfaces: bool = True, chunk: int = 1 << 20
) -> Raster:
  """Z-buffered visibility of triangles.

  Args:
    triangles: (T, 3, 3) float64 vertices in the camera frame (metres), wound counter-clockwise
      seen from outside when `cull_backfaces`.
    camera: intrinsics and image size.
    cull_backfaces: drop triangles whose outward normal points away from the camera (exact for
      closed, outward-wound meshes; halves the work).
    chunk: maximum (triangle, pixel) pairs evaluated at once (bounds memory).

  Returns:
    The visible triangle and its depth per pixel.
  """
  if triangles.ndim != 3 or triangles.shape[1:] != (3, 3):
    raise ValueError(f"triangles must be (T, 3, 3), got {triangles.shape}")
  height, width = camera.height, camera.width
  ok = np.all(triangles[..., 2] > _NEAR, axis=1)
  if cull_backfaces:
    normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    ok &= np.einsum("ij,ij->i", normal, triangles[:, 0]) < 0
  index = np.nonzero(ok)[0]
  u, v, z = _project(triangles[index], camera)
  a, b, c, area = _edge_coefficients(u, v)
  col0 = np.maximum(np.ceil(u.min(1)), 0).astype(np.int64)
  col1 = np.minimum(np.floor(u.max(1)), width - 1).astype(np.int64)
  row0 = np.maximum(np.ceil(v.min(1)), 0).astype(np.int64)
  row1 = np.minimum(np.floor(v.max(1)), height - 1).astype(np.int64)
  valid = (col1 >= col0) & (row1 >= row0) & (np.abs(area) > 1e-12)
  keep = np.nonzero(valid)[0]
  index, z, a, b, c = index[keep], z[keep], a[keep], b[keep], c[keep]
  col0, col1, row0, row1 = col0[keep], col1[keep], row0[keep], row1[keep]

  # Scanline spans: on row j, w_k >= -eps is a half-line in the column for each edge k, so the
  # covered columns are an interval; enumerating only those keeps long thin slivers cheap.
  box_h = row1 - row0 + 1
  t = np.repeat(np.arange(len(index)), box_h)
  row = row0[t] + np.arange(len(t)) - np.repeat(np.cumsum(box_h) - box_h, box_h)
  e = b[t] * row[:, None] + c[t]  # (R, 3): w_k = a_k col + e_k
  ak = a[t]
  with np.errstate(divide="ignore", invalid="ignore"):
    bound = (-_EPS - e) / ak
  lo = np.max(np.where(ak > 0, np.ceil(bound), -np.inf), axis=1)
  hi = np.min(np.where(ak < 0, np.floor(bound), np.inf), axis=1)
  empty = np.any((ak == 0) & (e < -_EPS), axis=1)
  lo = np.maximum(lo, col0[t])
  hi = np.minimum(hi, col1[t])
  span = np.where(empty | (hi < lo), 0, hi - lo + 1).astype(np.int64)
  lo = np.where(span > 0, lo, 0).astype(np.int64)
  nz = span > 0
  t, row, lo, span = t[nz], row[nz], lo[nz], span[nz]

  pixels, depths, faces = [], [], []
  ends = np.cumsum(span)
  start = 0
  while start < len(span):
    base = ends[start - 1] if start else 0
    stop = max(int(np.searchsorted(ends, base + chunk, side="right")), start + 1)
    n = span[start:stop]
    k = np.repeat(np.arange(start, stop), n)
    ti = t[k]
    col = lo[k] + np.arange(len(k)) - np.repeat(np.cumsum(n) - n, n)
    r = row[k]
    w = a[ti] * col[:, None] + b[ti] * r[:, None] + c[ti]
    inside = np.all(w >= -_EPS, axis=1)  # guards the spans' rounding at interval ends
    ti, col, r, w = ti[inside], col[inside], r[inside], w[inside]
    depths.append(1.0 / np.sum(w / z[ti], axis=1))
    pixels.append(r * width + col)
    faces.append(index[ti])
    start = stop
  face = np.full(height * width, -1, np.int64)
  zbuf = np.full(height * width, np.inf)
  if pixels:
    pixel, depth, tri = np.concatenate(pixels), np.concatenate(depths), np.concatenate(faces)
    np.minimum.at(zbuf, pixel, depth)
    win = depth <= zbuf[pixel]
    face[pixel[win]] = tri[win]
  return Raster(face, zbuf)


def perspective_weights(
  triangles: np.ndarray, face: np.ndarray, pixel: np.ndarray, camera: Camera
) -> np.ndarray:
  """(P, 3) perspective-correct barycentric weights of pixels on their visible triangles.

  Args:
    triangles: (T, 3, 3) camera-frame vertices, as given to `rasterize`.
    face: (P,) visible triangle of each pixel.
    pixel: (P,) flat pixel index row * W + col.
    camera: intrinsics.
  """
  u, v, z = _project(triangles[face], camera)
  a, b, c, _ = _edge_coefficients(u, v)
  col = (pixel % camera.width).astype(np.float64)
  row = (pixel // camera.width).astype(np.float64)
  w = (a * col[:, None] + b * row[:, None] + c) / z
  return w / w.sum(1, keepdims=True)
