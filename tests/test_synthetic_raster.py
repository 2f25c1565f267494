"""Tests of sphere_jax.synthetic.raster against brute-force per-pixel ray casting.

Oracles: ray-plane intersection and point-in-triangle tests per pixel in float64, and silhouettes
filled by OpenCV's contour tracer (a closed model has no holes).
"""

import cv2
import numpy as np

from sphere_jax.geometry import rotations
from sphere_jax.synthetic import raster, shapes


def test_rasteriser_matches_brute_force_and_culling():
  cam = raster.Camera(500.0, 500.0, 31.5, 23.5, 48, 64)
  rng = np.random.default_rng(0)
  tri = np.array([[[-0.03, -0.02, 0.5], [0.04, -0.01, 0.6], [0.0, 0.03, 0.55]]])
  vis = raster.rasterize(tri, cam, cull_backfaces=False)
  v, u = np.mgrid[0:48, 0:64]
  rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
  n = np.cross(tri[0, 1] - tri[0, 0], tri[0, 2] - tri[0, 0])
  z = (n @ tri[0, 0]) / (rays @ n)  # ray-plane intersection
  hit = rays * z[..., None]
  inside = np.ones((48, 64), bool)
  for k in range(3):  # same side of each edge as the opposite vertex, in 3D
    a, b, c = tri[0, k], tri[0, (k + 1) % 3], tri[0, (k + 2) % 3]
    inside &= np.cross(b - a, hit - a) @ n * (np.cross(b - a, c - a) @ n) >= 0
  covered = vis.face.reshape(48, 64) == 0
  assert inside.sum() > 100 and (covered == inside).mean() > 0.995
  np.testing.assert_allclose(vis.depth.reshape(48, 64)[covered], z[covered], atol=1e-12)
  # Closed, outward-wound models: back-face culling changes nothing, and silhouettes are hole-free.
  for c in range(6):
    m = shapes.build_model(1, "train", c, 0)
    a, b = rng.uniform(0, 6), rng.uniform(0, 6)
    rot = rotations.axis_rotation("x", a) @ rotations.axis_rotation("y", b)
    tris = (0.2 * m.mesh.vertices @ rot.T + [0.0, 0.0, 0.5])[m.mesh.faces]
    full = raster.rasterize(tris, raster.CAMERA25, cull_backfaces=False)
    culled = raster.rasterize(tris, raster.CAMERA25)
    np.testing.assert_array_equal(full.depth, culled.depth)
    chunked = raster.rasterize(tris, raster.CAMERA25, chunk=997)  # many small batches
    np.testing.assert_array_equal(chunked.depth, culled.depth)
    sil = np.isfinite(culled.depth).reshape(480, 640).astype(np.uint8)
    contours, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = cv2.drawContours(np.zeros_like(sil), contours, -1, 1, -1)
    assert sil.sum() > 1000 and (filled - sil).sum() == 0  # no holes inside the silhouette
