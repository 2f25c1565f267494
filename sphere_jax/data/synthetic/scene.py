"""One synthetic image: objects laid out on a table, a camera looking down at them, rendered.

World frame: y up, the table top is the plane y = 0. Objects stand upright-ish (random yaw, a
small tilt for most, a larger one for some), resting on the table and not interpenetrating;
a few untextured distractor primitives (boxes, cylinders, balls) may join them. The camera looks
at the group from 25-80 degrees elevation and 0.5-1.5 m, with a small roll, using the CAMERA25
intrinsics. Poses are object -> OpenCV camera: p_cam = scale * R @ (nocs - 0.5) + t.
"""

import functools
from typing import NamedTuple

import cv2
import numpy as np

from sphere_jax.data.synthetic import appearance, noise, render, shapes
from sphere_jax.data.synthetic import mesh as mesh_lib

SPLIT_CODES = {"train": 0, "val": 1}
MAX_RANGE = 5.0  # metres; farther surfaces read as invalid depth (0)
FLOOR_DROP = 0.72  # metres from the table top down to the floor


class Instance(NamedTuple):
  inst_id: int  # 1-based id in the mask
  model: shapes.Model
  scale: float  # metric diagonal of the tight box
  rotation: np.ndarray  # (3, 3) object -> camera
  translation: np.ndarray  # (3,) metres, camera frame
  look: appearance.Look


class Frame(NamedTuple):
  rgb: np.ndarray  # (H, W, 3) uint8 RGB
  depth: np.ndarray  # (H, W) uint16 millimetres, 0 invalid
  mask: np.ndarray  # (H, W) uint8 instance id, 255 background (table, floor, distractors)
  nocs: np.ndarray  # (H, W, 3) float64 unquantised NOCS, 0 outside instances
  part: np.ndarray  # (H, W) int8 material slot of the visible instance surface, -1 elsewhere
  instances: list[Instance]


@functools.lru_cache(maxsize=None)
def get_model(seed: int, split: str, category: int, index: int) -> shapes.Model:
  """Cached `shapes.build_model` (each worker builds a model the first time it needs it)."""
  return shapes.build_model(seed, split, category, index)


def _distractor(rng: np.random.Generator) -> mesh_lib.Mesh:
  kind = rng.integers(0, 3)
  if kind == 0:
    half = rng.uniform(0.3, 1.0, 3)
    return mesh_lib.box(-half, half, 0, rng.uniform(0.0, 0.2))
  if kind == 1:
    r, h = rng.uniform(0.3, 0.8), rng.uniform(0.5, 2.0)
    return mesh_lib.lathe([np.array([[0, 0], [r, 0]]), np.array([[r, 0], [r, h]]),
                           np.array([[r, h], [0, h]])], [0, 0, 0], segments=24)
  ang = np.linspace(-np.pi / 2, np.pi / 2, 12)
  return mesh_lib.lathe([np.stack([np.cos(ang), np.sin(ang)], 1)], [0], segments=24)


def _tilt(rng: np.random.Generator, category: int) -> np.ndarray:
  """Yaw about y times a tilt about a random horizontal axis (mostly small)."""
  if rng.random() < 0.75 or shapes.CATEGORIES[category] == "laptop":
    angle = min(abs(rng.normal(0.0, np.deg2rad(4.0))), np.deg2rad(10.0))
  else:
    angle = rng.uniform(np.deg2rad(8.0), np.deg2rad(30.0))
  axis_angle = rng.uniform(0, 2 * np.pi)
  axis = np.array([np.cos(axis_angle), 0.0, np.sin(axis_angle)])
  k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  tilt = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
  return tilt @ mesh_lib.rotation_y(rng.uniform(0, 2 * np.pi))


def _layout(rng, footprints: list[float]) -> np.ndarray:
  """(n, 2) table positions (x, z) of non-overlapping discs with the given radii."""
  placed: list[np.ndarray] = []
  region = 0.08 + 0.6 * sum(footprints) / max(len(footprints), 1) * np.sqrt(len(footprints))
  for radius in footprints:
    for attempt in range(200):
      grow = 1.0 + attempt / 40
      p = rng.uniform(-1, 1, 2) * region * grow
      if all(np.linalg.norm(p - q) >= radius + r + 0.01 for q, r in zip(placed, footprints)):
        break
    placed.append(p)
  return np.array(placed)


def _look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
  """World -> OpenCV camera rotation (rows: camera x right, y down, z forward)."""
  forward = (target - eye) / np.linalg.norm(target - eye)
  right = np.cross(forward, [0.0, 1.0, 0.0])
  right /= np.linalg.norm(right)
  down = np.cross(forward, right)
  c, s = np.cos(roll), np.sin(roll)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.stack([right, down, forward])


def sample_frame(seed: int, split: str, index: int, models_per_category: int,
                 depth_noise: bool = False, attempt: int = 0,
                 camera: render.Camera = render.CAMERA25) -> Frame:
  """Renders image `index` of `split`; every draw comes from RNGs seeded by (seed, split, index,
  attempt) and the scene folder (seed, split, index // 10), so output is worker-independent."""
  code = SPLIT_CODES[split]
  rng = np.random.default_rng([seed, 2, code, index, attempt])
  table = appearance.sample_table(np.random.default_rng([seed, 3, code, index // 10]))

  n = int(rng.integers(1, 5))
  categories = rng.integers(0, len(shapes.CATEGORIES), n)
  meshes, normals, scales, rot_w, looks, is_object = [], [], [], [], [], []
  for cat in categories:
    model = get_model(seed, split, int(cat), int(rng.integers(0, models_per_category)))
    lo, hi = shapes.METRIC_DIAGONAL[shapes.CATEGORIES[cat]]
    meshes.append(model)
    scales.append(rng.uniform(lo, hi))
    rot_w.append(_tilt(rng, int(cat)))
    looks.append(appearance.sample_look(int(cat), rng))
    is_object.append(True)
  for _ in range(rng.choice(3, p=[0.5, 0.3, 0.2])):
    m, _size = shapes.normalise(_distractor(rng))
    meshes.append(shapes.Model("distractor", -1, m, mesh_lib.vertex_normals(m), _size))
    scales.append(rng.uniform(0.05, 0.2))
    rot_w.append(mesh_lib.rotation_y(rng.uniform(0, 2 * np.pi)))
    look = appearance.sample_look(0, rng)
    looks.append(look._replace(pattern=np.zeros_like(look.pattern)))
    is_object.append(False)

  # Rest every object on the table: lowest vertex at y = 0, footprint disc for the layout.
  world = [s * m.mesh.vertices @ r.T for m, s, r in zip(meshes, scales, rot_w)]
  centres = [0.5 * (w[:, [0, 2]].min(0) + w[:, [0, 2]].max(0)) for w in world]
  radii = [float(np.max(np.linalg.norm(w[:, [0, 2]] - c, axis=1))) for w, c in zip(world, centres)]
  xz = _layout(rng, radii)
  t_world = [np.array([p[0] - c[0], -w[:, 1].min(), p[1] - c[1]])
             for p, c, w in zip(xz, centres, world)]

  obj_xz = xz[: len(categories)]
  target = np.array([obj_xz[:, 0].mean(), rng.uniform(0.0, 0.08), obj_xz[:, 1].mean()])
  target[[0, 2]] += rng.uniform(-0.05, 0.05, 2)
  extent = max(np.linalg.norm(p - target[[0, 2]]) + r for p, r in zip(obj_xz, radii))
  elevation = np.deg2rad(rng.uniform(25, 80))
  azimuth = rng.uniform(0, 2 * np.pi)
  d_min = min(max(0.5, 0.8 * extent / np.tan(np.deg2rad(22))), 1.5)
  distance = rng.uniform(d_min, max(d_min, 1.5))
  eye = target + distance * np.array([np.cos(elevation) * np.sin(azimuth), np.sin(elevation),
                                      np.cos(elevation) * np.cos(azimuth)])
  r_wc = _look_at(eye, target, np.deg2rad(rng.uniform(-8, 8)))
  light_el, light_az = np.deg2rad(rng.uniform(30, 85)), rng.uniform(0, 2 * np.pi)
  light_w = np.array([np.cos(light_el) * np.sin(light_az), np.sin(light_el),
                      np.cos(light_el) * np.cos(light_az)])
  light = appearance.Light(r_wc @ light_w, rng.uniform(0.6, 1.0) * (1 + rng.uniform(-0.08, 0.08, 3)),
                           float(rng.uniform(0.25, 0.5)))

  instances = []
  for k in range(len(meshes)):
    instances.append(Instance(k + 1 if is_object[k] else 0, meshes[k], float(scales[k]),
                              r_wc @ rot_w[k], r_wc @ (t_world[k] - eye), looks[k]))
  frame = _render(instances, table, light, r_wc, eye, target, rng, camera, depth_noise)
  return frame._replace(instances=[i for i in instances if i.inst_id > 0])


def _render(instances, table, light, r_wc, eye, target, rng, camera, depth_noise) -> Frame:
  h, w = camera.height, camera.width
  rays = render.pixel_rays(camera)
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
  raster = render.rasterize(tris, camera)

  # Table top (a finite rectangle) and the floor below, ray-cast analytically; both planes have
  # the normal `up_c`, so one dot product per pixel serves both.
  up_c = r_wc[:, 1]
  denom = rays @ up_c
  z_table = render.plane_depth_from(denom, -eye[1])
  z_floor = render.plane_depth_from(denom, -FLOOR_DROP - eye[1])
  rays32 = render.pixel_rays(camera, np.float32)
  rays_xz = rays32 @ r_wc[:, [0, 2]].astype(np.float32)
  finite = np.isfinite(z_table)
  hit_xz = np.where(finite, z_table, 0.0).astype(np.float32)[:, None] * rays_xz
  hit_xz += eye[[0, 2]].astype(np.float32)
  on_table = finite & np.all(np.abs(hit_xz - target[[0, 2]]) <= table.half_extent, axis=1)
  z_bg = np.where(on_table, z_table, z_floor)
  obj = raster.depth < z_bg
  z = np.where(obj, raster.depth, z_bg)
  depth = np.where(z < MAX_RANGE, z, 0.0)

  rgb = np.empty((h * w, 3), np.float32)
  mask = np.full(h * w, 255, np.uint8)
  nocs = np.zeros((h * w, 3))
  part = np.full(h * w, -1, np.int8)
  facing = np.abs(denom) / np.linalg.norm(rays, axis=1) if depth_noise else None
  dark = np.zeros(h * w, bool)

  pix = np.nonzero(obj)[0]
  face = raster.face[pix]
  weights = render.perspective_weights(tris, face, pix, camera)
  normal = np.einsum("pk,pkc->pc", weights, norms[faces[face]])
  normal /= np.linalg.norm(normal, axis=1, keepdims=True)
  point = raster.depth[pix, None] * rays[pix]
  inst_of = face_inst[face]
  part_of = face_part[face]
  for k, inst in enumerate(instances):
    sel = inst_of == k
    if not sel.any():
      continue
    p = pix[sel]
    v = (point[sel] - inst.translation) @ inst.rotation / inst.scale  # R^T (p - t) / s
    albedo = appearance.object_albedo(inst.look, part_of[sel], v)
    rgb[p] = appearance.shade(albedo, normal[sel], point[sel], light,
                              inst.look.specular[part_of[sel]], inst.look.shininess[part_of[sel]])
    if facing is not None:
      facing[p] = np.abs(np.sum(normal[sel] * point[sel], 1)) / np.linalg.norm(point[sel], axis=1)
    if inst.inst_id > 0:
      mask[p] = inst.inst_id
      nocs[p] = v + 0.5
      part[p] = part_of[sel]
      dark[p] = inst.look.dark_glossy[part_of[sel]]

  # Background: flat planes under a directional light, so the diffuse term is one constant;
  # the soft contact shadows are smooth, so they are evaluated on a 4x coarser grid.
  diffuse = (light.ambient + max(float(up_c @ light.direction), 0.0) * light.color).astype(np.float32)
  floor_z = z_floor.astype(np.float32)[:, None] * rays_xz + eye[[0, 2]].astype(np.float32)
  xz = np.where(on_table[:, None], hit_xz, floor_z)
  albedo = np.where(on_table[:, None], appearance.table_albedo(table, xz),
                    table.floor.astype(np.float32))
  shadow = _contact_shadow(instances, r_wc, eye, light, xz, on_table, h, w)
  bg = ~obj
  rgb[bg] = albedo[bg] * (shadow[bg, None] * diffuse)
  miss = bg & ~np.isfinite(z_bg)
  rgb[miss] = np.array([0.55, 0.58, 0.62], np.float32) * (0.6 + rays32[miss, 1:2] ** 2)

  exposure = rng.uniform(0.85, 1.2)
  rgb *= np.float32(exposure * 255.0)
  rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(3.0) + np.float32(0.5)
  rgb = np.clip(rgb, 0.0, 255.0).astype(np.uint8)
  if depth_noise:
    depth = noise.corrupt_depth(depth.reshape(h, w), facing.reshape(h, w), dark.reshape(h, w),
                                rng).reshape(-1)
  depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
  return Frame(rgb.reshape(h, w, 3), depth_mm.reshape(h, w), mask.reshape(h, w),
               nocs.reshape(h, w, 3), part.reshape(h, w), instances)


def _contact_shadow(instances, r_wc, eye, light, xz, on_table, h, w) -> np.ndarray:
  """(H * W,) float32 darkening of the table under each object, offset away from the light."""
  step = 4
  grid = xz.reshape(h, w, 2)[step // 2 :: step, step // 2 :: step].reshape(-1, 2)
  shade = np.ones(len(grid), np.float32)
  light_w = r_wc.T @ light.direction
  for inst in instances:
    c = (r_wc.T @ inst.translation + eye)[[0, 2]]
    c = c - light_w[[0, 2]] / max(light_w[1], 0.3) * 0.3 * inst.scale
    d2 = np.sum((grid - c.astype(np.float32)) ** 2, 1) / np.float32((0.35 * inst.scale) ** 2)
    shade *= 1.0 - 0.45 * np.exp(-np.minimum(d2, 30.0))
  full = cv2.resize(shade.reshape(h // step, w // step), (w, h), interpolation=cv2.INTER_LINEAR)
  return np.where(on_table, full.reshape(-1), np.float32(1.0))
