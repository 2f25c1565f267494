"""Triangle meshes for the procedural objects: a container and the primitives they are built from.

Every primitive is a closed surface whose faces are wound counter-clockwise seen from outside
(outward normals): `_orient_outward` enforces it from the signed volume, so the renderer may cull
back faces. Vertices are duplicated along creases so that area-weighted vertex normals give
smooth shading on curved patches and sharp edges where patches meet.
"""

from typing import NamedTuple

import numpy as np


class Mesh(NamedTuple):
  """A triangle mesh with one material slot ("part") per face."""

  vertices: np.ndarray  # (V, 3) float64
  faces: np.ndarray  # (F, 3) int64, counter-clockwise seen from outside
  parts: np.ndarray  # (F,) int8: material slot of each face (0 = main body)


def merge(meshes: list[Mesh]) -> Mesh:
  """Concatenates meshes into one (components stay separate surfaces)."""
  offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
  return Mesh(
    np.concatenate([m.vertices for m in meshes]),
    np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]),
    np.concatenate([m.parts for m in meshes]),
  )


def transform(mesh: Mesh, rotation: np.ndarray, translation=(0.0, 0.0, 0.0)) -> Mesh:
  """Applies x -> rotation @ x + translation (a proper rotation keeps the winding outward)."""
  return mesh._replace(vertices=mesh.vertices @ np.asarray(rotation).T + np.asarray(translation))


def signed_volume(mesh: Mesh) -> float:
  """Volume enclosed by a closed mesh; positive iff the faces are wound outward."""
  a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
  return float(np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0)


def _orient_outward(mesh: Mesh) -> Mesh:
  if signed_volume(mesh) < 0:
    return mesh._replace(faces=mesh.faces[:, ::-1].copy())
  return mesh


def face_normals(mesh: Mesh) -> np.ndarray:
  """(F, 3) unnormalised face normals (length = twice the face area)."""
  a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
  return np.cross(b - a, c - a)


def vertex_normals(mesh: Mesh) -> np.ndarray:
  """(V, 3) unit area-weighted vertex normals."""
  fn = face_normals(mesh)
  vn = np.zeros_like(mesh.vertices)
  for k in range(3):
    np.add.at(vn, mesh.faces[:, k], fn)
  return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def lathe(strips: list[np.ndarray], parts: list[int], segments: int = 48) -> Mesh:
  """Surface of revolution about +y from a profile given as smooth strips.

  Args:
    strips: list of (n_i, 2) arrays of (radius, y); strip i ends where strip i+1 starts (the
      shared point becomes a crease). The first point of the first strip and the last point of
      the last strip must lie on the axis (radius 0) so that the surface is closed.
    parts: material slot of each strip.
    segments: number of angular segments.

  Returns:
    The closed mesh, outward wound.
  """
  theta = 2 * np.pi * np.arange(segments) / segments
  cos, sin = np.cos(theta), np.sin(theta)
  vertices, faces, face_parts = [], [], []
  count = 0
  for strip, part in zip(strips, parts):
    strip = np.asarray(strip, np.float64)
    rings = []  # per profile point: (indices of its ring) or a single apex index
    for r, y in strip:
      if r <= 1e-9:
        vertices.append(np.array([[0.0, y, 0.0]]))
        rings.append(np.full(segments, count))
        count += 1
      else:
        vertices.append(np.stack([r * cos, np.full(segments, y), r * sin], axis=1))
        rings.append(count + np.arange(segments))
        count += segments
    for a, b in zip(rings[:-1], rings[1:]):
      a1, b1 = np.roll(a, -1), np.roll(b, -1)
      tri = np.concatenate([np.stack([a, b, b1], 1), np.stack([a, b1, a1], 1)])
      # Drop the degenerate half of each quad next to an apex.
      tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
      faces.append(tri)
      face_parts.append(np.full(len(tri), part, np.int8))
  mesh = Mesh(np.concatenate(vertices), np.concatenate(faces), np.concatenate(face_parts))
  return _orient_outward(mesh)


def tube(
  curve: np.ndarray, radius_in_plane: float, radius_normal: float, part: int, segments: int = 16
) -> Mesh:
  """A closed tube with elliptical cross-section swept along a curve in the z = 0 plane.

  Args:
    curve: (n, 3) centre line with z = 0.
    radius_in_plane: cross-section semi-axis within the curve's plane.
    radius_normal: cross-section semi-axis along z.
    part: material slot.
    segments: points around the cross-section.
  """
  tangent = np.gradient(curve, axis=0)
  tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
  normal = np.stack([-tangent[:, 1], tangent[:, 0], np.zeros(len(curve))], axis=1)
  phi = 2 * np.pi * np.arange(segments) / segments
  ring = (
    curve[:, None, :]
    + radius_in_plane * np.cos(phi)[None, :, None] * normal[:, None, :]
    + radius_normal * np.sin(phi)[None, :, None] * np.array([0.0, 0.0, 1.0])
  )
  n = len(curve)
  idx = np.arange(n * segments).reshape(n, segments)
  a, b = idx[:-1], idx[1:]
  a1, b1 = np.roll(a, -1, axis=1), np.roll(b, -1, axis=1)
  side = np.concatenate([np.stack([a, b1, b], -1), np.stack([a, a1, b1], -1)]).reshape(-1, 3)
  # End caps: fans around the two end points of the centre line (separate vertices: sharp rim).
  cap_v = [ring[0], ring[-1], curve[:1], curve[-1:]]
  base = n * segments
  c0, c1 = base + np.arange(segments), base + segments + np.arange(segments)
  cen0, cen1 = base + 2 * segments, base + 2 * segments + 1
  caps = np.concatenate(
    [
      np.stack([np.full(segments, cen0), np.roll(c0, -1), c0], 1),
      np.stack([np.full(segments, cen1), c1, np.roll(c1, -1)], 1),
    ]
  )
  vertices = np.concatenate([ring.reshape(-1, 3)] + cap_v)
  faces = np.concatenate([side, caps])
  mesh = Mesh(vertices, faces, np.full(len(faces), part, np.int8))
  return _orient_outward(mesh)


def prism(
  polygon: np.ndarray, z0: float, z1: float, part: int, cap_part: int | None = None
) -> Mesh:
  """A convex polygon in the xy-plane extruded from z0 to z1 (smooth sides, sharp caps).

  Args:
    polygon: (n, 2) convex polygon, any orientation.
    z0, z1: extrusion range along z.
    part: material slot of the sides.
    cap_part: material slot of the two caps (default: `part`).
  """
  n = len(polygon)
  cap_part = part if cap_part is None else cap_part
  lo = np.concatenate([polygon, np.full((n, 1), z0)], 1)
  hi = np.concatenate([polygon, np.full((n, 1), z1)], 1)
  centre = polygon.mean(0)
  i = np.arange(n)
  j = np.roll(i, -1)
  side = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
  # Cap vertices: 2n .. 3n-1 (bottom), 3n .. 4n-1 (top), 4n / 4n + 1 the centres.
  bottom = np.stack([np.full(n, 4 * n), 2 * n + j, 2 * n + i], 1)
  top = np.stack([np.full(n, 4 * n + 1), 3 * n + i, 3 * n + j], 1)
  vertices = np.concatenate([lo, hi, lo, hi, [[*centre, z0], [*centre, z1]]])
  faces = np.concatenate([side, bottom, top])
  parts = np.concatenate([np.full(2 * n, part), np.full(2 * n, cap_part)]).astype(np.int8)
  # Side and caps are wound consistently for a counter-clockwise polygon; a clockwise one flips
  # all of them, which the signed-volume test undoes.
  return _orient_outward(Mesh(vertices, faces, parts))


def rounded_rect(width: float, height: float, radius: float, corner_points: int = 5) -> np.ndarray:
  """(4 * corner_points, 2) convex rounded rectangle centred at 0, counter-clockwise."""
  radius = min(radius, 0.5 * min(width, height) - 1e-6)
  hx, hy = 0.5 * width - radius, 0.5 * height - radius
  pts = []
  for k, (sx, sy) in enumerate([(1, 1), (-1, 1), (-1, -1), (1, -1)]):
    ang = np.linspace(0, np.pi / 2, corner_points) + k * np.pi / 2
    pts.append(np.stack([sx * hx + radius * np.cos(ang), sy * hy + radius * np.sin(ang)], 1))
  return np.concatenate(pts)


def box(lo, hi, part: int, corner_radius: float = 0.0) -> Mesh:
  """Axis-aligned box [lo, hi], optionally with rounded vertical (z-parallel) edges."""
  lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
  size = hi - lo
  if corner_radius > 0:
    poly = rounded_rect(size[0], size[1], corner_radius)
  else:
    poly = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]) * size[:2]
  m = prism(poly, lo[2], hi[2], part)
  return transform(m, np.eye(3), [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.0])


def sample_surface(mesh: Mesh, count: int, rng: np.random.Generator) -> np.ndarray:
  """(count, 3) points uniform over the surface area."""
  a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
  area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
  tri = rng.choice(len(area), size=count, p=area / area.sum())
  r1, r2 = rng.random(count), rng.random(count)
  s = np.sqrt(r1)
  w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
  return w0[:, None] * a[tri] + w1[:, None] * b[tri] + w2[:, None] * c[tri]


def farthest_point_sample(points: np.ndarray, count: int) -> np.ndarray:
  """Indices of `count` farthest-point samples starting from index 0 (as SPD's shape_data)."""
  points = np.asarray(points, np.float64)
  sq = np.einsum("ij,ij->i", points, points)
  chosen = np.zeros(count, np.int64)
  dist = np.full(len(points), np.inf)
  new = np.empty_like(dist)
  for k in range(1, count):
    p = points[chosen[k - 1]]
    # |x - p|^2 = |x|^2 - 2 x.p + |p|^2, updated in place: this loop is the model-export cost.
    np.dot(points, -2.0 * p, out=new)
    new += sq + sq[chosen[k - 1]]
    np.minimum(dist, new, out=dist)
    chosen[k] = int(np.argmax(dist))
  return chosen
