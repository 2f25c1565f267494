"""Renders a sampled scene to colour, depth, instance mask, NOCS map and part map.

Objects go through the z-buffered rasteriser (`raster`); each visible object pixel's surface
point is z * ray, mapped back to the object frame by the inverse pose, so its NOCS value and
its depth agree exactly (up to float64 rounding). The table top and the floor are planes: their
depth is ray-cast per pixel and their texture is a homography warp of a per-scene texture image
(cv2.warpPerspective), the cheapest way to texture a plane with filtering.
"""

import functools
from typing import NamedTuple

import cv2
import numpy as np

from sphere_jax.synthetic import appearance, noise, raster, shapes

MAX_RANGE = 5.0  # metres; farther surfaces read as invalid depth (0)
FLOOR_DROP = 0.72  # metres from the table top down to the floor
TEXEL = 0.0025  # metres per table texture pixel
SHADOW_STEP = 4  # contact shadows are evaluated on a grid this many texels apart


@functools.cache
def _noise_bank() -> np.ndarray:
  """Pixel noise (Gaussian, 1 level of 255, plus the 0.5 of rounding) drawn once per process
  from a fixed seed; each image reads it at a random offset, far cheaper than fresh draws.
  (Mild on purpose: stronger noise makes the colour PNGs much larger, 230 / 390 / 450 KB at
  sigma 0 / 1 / 2, for little realism.)"""
  bank = np.random.default_rng(1234).standard_normal(1 << 22, dtype=np.float32)
  bank += 0.5
  bank.setflags(write=False)
  return bank


def _sensor_noise(rng: np.random.Generator, shape) -> np.ndarray:
  size = int(np.prod(shape))
  start = int(rng.integers(0, len(_noise_bank()) - size))
  return _noise_bank()[start : start + size].reshape(shape)


class Instance(NamedTuple):
  inst_id: int  # 1-based id in the mask; 0 for distractors (never in the mask)
  model: shapes.Model
  scale: float  # metric diagonal of the tight box
  rotation: np.ndarray  # (3, 3) object -> camera
  translation: np.ndarray  # (3,) metres, camera frame
  look: appearance.Look


class View(NamedTuple):
  """Camera placement and lighting of one image."""

  r_wc: np.ndarray  # (3, 3) world -> camera rotation
  eye: np.ndarray  # (3,) camera centre in the world (y up, table top y = 0)
  table_centre: np.ndarray  # (2,) world (x, z) of the table's centre
  light: appearance.Light


class Frame(NamedTuple):
  rgb: np.ndarray  # (H, W, 3) uint8 RGB
  depth: np.ndarray  # (H, W) uint16 millimetres, 0 invalid
  mask: np.ndarray  # (H, W) uint8 instance id, 255 background (table, floor, distractors)
  nocs: np.ndarray  # (H, W, 3) float64 unquantised NOCS, 0 outside instances
  part: np.ndarray  # (H, W) int8 material slot of the visible instance surface, -1 elsewhere
  instances: list[Instance]  # the category instances (inst_id >= 1)


def table_texture(look: appearance.TableLook) -> np.ndarray:
  """(rows, cols, 4) uint8 RGBA texture of the table top, rows along world z, cols along x;
  alpha 255 marks the table (the warp's border is 0, so alpha also gives the table outline).

  The pattern is evaluated every 2 texels and upsampled (cubic): it is smooth at that scale and
  this is the per-scene cost of the background.
  """
  cols, rows = np.ceil(2 * look.half_extent / TEXEL).astype(int)
  step = 2 * TEXEL
  x = (np.arange((cols + 1) // 2, dtype=np.float32) + 0.5) * step - look.half_extent[0]
  z = (np.arange((rows + 1) // 2, dtype=np.float32) + 0.5) * step - look.half_extent[1]
  xz = np.stack(np.broadcast_arrays(x[None, :], z[:, None]), -1).reshape(-1, 2)
  coarse = (appearance.table_albedo(look, xz) * 255 + 0.5).astype(np.uint8)
  coarse = coarse.reshape(len(z), len(x), 3)
  rgb = cv2.resize(coarse, (2 * len(x), 2 * len(z)), interpolation=cv2.INTER_CUBIC)[:rows, :cols]
  return np.concatenate([rgb, np.full((rows, cols, 1), 255, np.uint8)], -1)


def _plane_homography(camera: raster.Camera, view: View, plane_y: float, half_extent):
  """3x3 map from image pixels (u, v, 1) to table-texture pixels (col, row, 1) on y = plane_y.

  A pixel's world ray is q = R^T K^-1 (u, v, 1); it meets the plane at eye + t q with
  t = -(eye_y - plane_y) / q_y, whose (x, z) is, homogeneously, A q below.
  """
  k_inv = np.array(
    [
      [1 / camera.fx, 0, -camera.cx / camera.fx],
      [0, 1 / camera.fy, -camera.cy / camera.fy],
      [0, 0, 1],
    ]
  )
  ex, ey, ez = view.eye[0], view.eye[1] - plane_y, view.eye[2]
  a = np.array([[-ey, ex, 0.0], [0.0, ez, -ey], [0.0, 1.0, 0.0]])
  (cx, cz), (hx, hz) = view.table_centre, half_extent
  to_texel = np.array(
    [[1 / TEXEL, 0, (hx - cx) / TEXEL - 0.5], [0, 1 / TEXEL, (hz - cz) / TEXEL - 0.5], [0, 0, 1]]
  )
  return to_texel @ a @ view.r_wc.T @ k_inv


def _contact_shadow(instances, view: View, table: appearance.TableLook, shape) -> np.ndarray:
  """(rows, cols) float32 darkening of the table under each object, pushed away from the light,
  on the coarse shadow grid of the table texture."""
  rows, cols = (-(-np.asarray(shape) // SHADOW_STEP)).astype(int)
  step = SHADOW_STEP * TEXEL
  x = (
    np.arange(cols, dtype=np.float32) * step
    + 0.5 * step
    - table.half_extent[0]
    + view.table_centre[0]
  )
  z = (
    np.arange(rows, dtype=np.float32) * step
    + 0.5 * step
    - table.half_extent[1]
    + view.table_centre[1]
  )
  shade = np.ones((rows, cols), np.float32)
  light_w = view.r_wc.T @ view.light.direction
  for inst in instances:
    c = (view.r_wc.T @ inst.translation + view.eye)[[0, 2]]
    c = c - light_w[[0, 2]] / max(light_w[1], 0.3) * 0.3 * inst.scale
    inv = np.float32(1.0 / (0.35 * inst.scale) ** 2)
    d2 = ((x[None, :] - np.float32(c[0])) ** 2 + (z[:, None] - np.float32(c[1])) ** 2) * inv
    shade *= 1.0 - 0.45 * np.exp(-np.minimum(d2, 30.0))
  return shade


def _background(instances, view, table, tex, camera, gain_scale):
  """(H * W, 3) float32 shaded table/floor colour (times `gain_scale`) and the on-table alpha."""
  h, w = camera.height, camera.width
  m = _plane_homography(camera, view, 0.0, table.half_extent)
  flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
  warped = cv2.warpPerspective(
    tex, m, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0)
  ).reshape(-1, 4)
  shadow_grid = _contact_shadow(instances, view, table, tex.shape[:2])
  f = SHADOW_STEP
  to_grid = np.array([[1 / f, 0, -(f - 1) / (2 * f)], [0, 1 / f, -(f - 1) / (2 * f)], [0, 0, 1]])
  shadow = cv2.warpPerspective(
    shadow_grid, to_grid @ m, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=1.0
  ).reshape(-1)
  light = view.light
  diffuse = light.ambient + max(float(view.r_wc[:, 1] @ light.direction), 0.0) * light.color
  gain = (diffuse * (gain_scale / 255.0)).astype(np.float32)
  rgb = warped[:, :3] * (shadow[:, None] * gain)
  # Floor colour outside the table; alpha blends the two along the (filtered) table edge.
  alpha = warped[:, 3]
  edge = np.nonzero(alpha < 255)[0]
  rgb[edge] += (255 - alpha[edge, None]).astype(np.float32) * (table.floor * gain).astype(
    np.float32
  )
  return rgb, alpha


def render(
  instances: list[Instance],
  view: View,
  table: appearance.TableLook,
  texture: np.ndarray,
  rng: np.random.Generator,
  depth_noise: bool = False,
  camera: raster.Camera = raster.CAMERA25,
) -> Frame:
  """Renders the instances (category objects and distractors) on the table.

  Args:
    instances: everything on the table, posed in the camera frame.
    view: camera placement and light.
    table: the table's look; texture: its `table_texture`.
    rng: the image's generator (exposure, sensor noise, depth corruption).
    depth_noise: corrupt the depth (`noise.corrupt_depth`).
    camera: intrinsics and image size.
  """
  h, w = camera.height, camera.width
  rays = raster.pixel_rays(camera)
  verts, norms, faces, face_inst, face_part = [], [], [], [], []
  offset = 0
  for k, inst in enumerate(instances):
    m = inst.model
    verts.append(inst.scale * m.mesh.vertices @ inst.rotation.T + inst.translation)
    norms.append(m.normals @ inst.rotation.T)
    faces.append(m.mesh.faces + offset)
    face_inst.append(np.full(len(m.mesh.faces), k))
    face_part.append(m.mesh.parts)
    offset += len(m.mesh.vertices)
  verts, norms, faces = np.concatenate(verts), np.concatenate(norms), np.concatenate(faces)
  face_inst, face_part = np.concatenate(face_inst), np.concatenate(face_part)
  tris = verts[faces]
  vis = raster.rasterize(tris, camera)

  # Both planes share the normal up_c, so one division per pixel gives both depths: the camera
  # is above them, so a ray meets them (z > 0) iff it points down (denom < 0).
  up_c = view.r_wc[:, 1]
  with np.errstate(divide="ignore"):
    inv = -1.0 / (rays @ up_c)
  exposure = np.float32(rng.uniform(0.85, 1.2) * 255.0)
  rgb, alpha = _background(instances, view, table, texture, camera, exposure)
  on_table = alpha >= 128
  z_bg = inv * np.where(on_table, view.eye[1], FLOOR_DROP + view.eye[1])
  z_bg[~(z_bg > 0)] = np.inf  # rays at or above the horizon
  obj = vis.depth < z_bg
  z = np.minimum(vis.depth, z_bg)
  miss = np.isinf(z)
  rgb[miss] = np.array([0.55, 0.58, 0.62], np.float32) * exposure

  mask = np.full(h * w, 255, np.uint8)
  nocs = np.zeros((h * w, 3))
  part = np.full(h * w, -1, np.int8)
  facing = np.abs(1.0 / inv) / np.linalg.norm(rays, axis=1) if depth_noise else None
  dark = np.zeros(h * w, bool)

  pix = np.nonzero(obj)[0]
  face = vis.face[pix]
  weights = raster.perspective_weights(tris, face, pix, camera)
  normal = np.einsum("pk,pkc->pc", weights, norms[faces[face]])
  normal /= np.linalg.norm(normal, axis=1, keepdims=True)
  point = vis.depth[pix, None] * rays[pix]
  inst_of, part_of = face_inst[face], face_part[face]
  for k, inst in enumerate(instances):
    sel = inst_of == k
    if not sel.any():
      continue
    p, pt, parts = pix[sel], point[sel], part_of[sel]
    v = (pt - inst.translation) @ inst.rotation / inst.scale  # R^T (p - t) / s
    albedo = appearance.object_albedo(inst.look, parts, v)
    rgb[p] = exposure * appearance.shade(
      albedo, normal[sel], pt, view.light, inst.look.specular[parts], inst.look.shininess[parts]
    )
    if facing is not None:
      facing[p] = np.abs(np.sum(normal[sel] * pt, 1)) / np.linalg.norm(pt, axis=1)
    if inst.inst_id > 0:
      mask[p] = inst.inst_id
      nocs[p] = v + 0.5
      part[p] = parts
      dark[p] = inst.look.dark_glossy[parts]

  rgb += _sensor_noise(rng, rgb.shape)
  rgb = np.clip(rgb, 0.0, 255.0, out=rgb).astype(np.uint8)
  depth = np.where(z < MAX_RANGE, z, 0.0)
  if depth_noise:
    depth = noise.corrupt_depth(
      depth.reshape(h, w), facing.reshape(h, w), dark.reshape(h, w), rng
    ).reshape(-1)
  depth_mm = np.clip(depth * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
  return Frame(
    rgb.reshape(h, w, 3),
    depth_mm.reshape(h, w),
    mask.reshape(h, w),
    nocs.reshape(h, w, 3),
    part.reshape(h, w),
    [i for i in instances if i.inst_id > 0],
  )
