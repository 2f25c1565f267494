"""Samples one synthetic image: objects laid out on a table and a camera looking down at them.

World frame: y up, the table top is the plane y = 0. Objects stand upright-ish (random yaw, a
small tilt for most, up to 30 degrees for a quarter of the non-laptops), resting on the table
and not interpenetrating; up to two untextured distractor primitives (boxes, cylinders, balls)
may join them. The camera looks at the group from 25-80 degrees elevation and 0.5-1.5 m with a
small roll, using the CAMERA25 intrinsics. The hard split adds standing boards in front of
the objects (`_occluders`), from an RNG stream of their own. Poses are object -> OpenCV camera:
p_cam = scale * R @ (nocs - 0.5) + t.
"""

import functools

import numpy as np

from sphere_jax.geometry import rotations
from sphere_jax.synthetic import appearance, raster, render, shapes
from sphere_jax.synthetic import hard as hard_lib
from sphere_jax.synthetic import mesh as mesh_lib

SPLIT_CODES = {"train": 0, "val": 1}
IMAGES_PER_SCENE = 10  # CAMERA25 folders hold 10 images; they share the table here


@functools.cache
def get_model(seed: int, split: str, category: int, index: int) -> shapes.Model:
  """Cached `shapes.build_model` (each worker builds a model the first time it needs it)."""
  return shapes.build_model(seed, split, category, index)


@functools.lru_cache(maxsize=2)
def scene_table(seed: int, split: str, scene_id: int):
  """(TableLook, RGBA texture) shared by the images of a scene folder."""
  look = appearance.sample_table(np.random.default_rng([seed, 3, SPLIT_CODES[split], scene_id]))
  return look, render.table_texture(look)


NUM_DISTRACTORS = 24  # distinct distractor primitives (boxes, cylinders, balls)


@functools.cache
def get_distractor(index: int) -> shapes.Model:
  """Distractor primitive `index` (cached: building meshes per image would cost more)."""
  rng = np.random.default_rng([4, index])
  kind = index % 3
  if kind == 0:
    half = rng.uniform(0.3, 1.0, 3)
    mesh = mesh_lib.box(-half, half, 0, rng.uniform(0.0, 0.2))
  elif kind == 1:
    r, h = rng.uniform(0.3, 0.8), rng.uniform(0.5, 2.0)
    strips = [np.array([[0, 0], [r, 0]]), np.array([[r, 0], [r, h]]), np.array([[r, h], [0, h]])]
    mesh = mesh_lib.lathe(strips, [0, 0, 0], segments=24)
  else:
    ang = np.linspace(-np.pi / 2, np.pi / 2, 12)
    mesh = mesh_lib.lathe([np.stack([np.cos(ang), np.sin(ang)], 1)], [0], segments=24)
  mesh, size = shapes.normalise(mesh)
  return shapes.Model(f"distractor_{index}", -1, mesh, mesh_lib.vertex_normals(mesh), size)


def _orientation(rng: np.random.Generator, category: int) -> np.ndarray:
  """Object -> world rotation: a tilt about a random horizontal axis after a random yaw."""
  if rng.random() < 0.75 or shapes.CATEGORIES[category] == "laptop":
    angle = min(abs(rng.normal(0.0, np.deg2rad(4.0))), np.deg2rad(10.0))
  else:
    angle = rng.uniform(np.deg2rad(8.0), np.deg2rad(30.0))
  axis_angle = rng.uniform(0, 2 * np.pi)
  axis = np.array([np.cos(axis_angle), 0.0, np.sin(axis_angle)])
  k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  tilt = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
  return tilt @ rotations.axis_rotation("y", rng.uniform(0, 2 * np.pi))


def _layout(rng, radii: list[float]) -> np.ndarray:
  """(n, 2) table positions (x, z) of non-overlapping discs with the given radii."""
  placed: list[np.ndarray] = []
  region = 0.03 + 0.5 * np.mean(radii) * np.sqrt(len(radii))
  for radius in radii:
    for attempt in range(200):
      p = rng.uniform(-1, 1, 2) * region * (1.0 + attempt / 40)
      if all(np.linalg.norm(p - q) >= radius + r + 0.01 for q, r in zip(placed, radii)):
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


def _occluder_model(width: float, height: float, thickness: float) -> tuple[shapes.Model, float]:
  """A standing board (a cereal box, a book) of the given metric size: (model, diagonal)."""
  half = 0.5 * np.array([width, height, thickness])
  mesh, size = shapes.normalise(mesh_lib.box(-half, half, 0))
  model = shapes.Model("occluder", -1, mesh, mesh_lib.vertex_normals(mesh), size)
  return model, float(2 * np.linalg.norm(half))


def _occluders(rng, params, xz, radii, heights, num_objects: int, eye: np.ndarray) -> list:
  """Extra occluders between the camera and the objects (the hard split).

  Each is a board standing on the table in front of an object, facing the camera, clear of
  everything placed; its height hides a fraction `occluder_cover` of the object's height as the
  camera sees it: from elevation tan(e) = eye height / ground distance, a board at distance d
  in front must be h_obj + d tan(e) tall to hide the whole object (capped at
  `occluder_max_height`, so a near top-down view is hardly occluded). Returns (model, scale,
  world rotation, look, world translation) tuples.
  """
  placed = list(zip(list(xz), radii))
  out = []
  for k in range(int(rng.integers(params.occluders[0], params.occluders[1] + 1))):
    j = (k + int(rng.integers(0, num_objects))) % num_objects
    toward = eye[[0, 2]] - xz[j]
    reach = float(np.linalg.norm(toward))
    toward /= reach
    side = np.array([-toward[1], toward[0]])
    cover = rng.uniform(*params.occluder_cover)
    look = appearance.sample_look(0, rng)
    for _ in range(20):
      width = rng.uniform(*params.occluder_width) * 2 * radii[j]
      thickness = rng.uniform(*params.occluder_thickness)
      d = radii[j] + 0.5 * thickness + rng.uniform(0.005, 0.06)
      p = xz[j] + d * toward + rng.uniform(-0.3, 0.3) * radii[j] * side
      tan_e = eye[1] / max(float(np.linalg.norm(eye[[0, 2]] - p)), 1e-3)
      height = min(cover * (heights[j] + d * tan_e), params.occluder_max_height)
      radius = 0.5 * float(np.hypot(width, thickness))
      clear = all(np.linalg.norm(p - q) >= radius + r + 0.005 for q, r in placed)
      if clear and d <= 0.8 * reach and np.linalg.norm(eye[[0, 2]] - p) >= radius + 0.05:
        placed.append((p, radius))
        model, scale = _occluder_model(width, height, thickness)
        # Width along `side`: axis_rotation("y", a) takes x to (cos a, 0, -sin a).
        yaw = np.arctan2(-side[1], side[0]) + np.deg2rad(rng.uniform(-15, 15))
        t = np.array([p[0], 0.5 * height, p[1]])
        out.append(
          (
            model,
            scale,
            rotations.axis_rotation("y", yaw),
            look._replace(pattern=np.zeros_like(look.pattern)),
            t,
          )
        )
        break
  return out


def sample_frame(
  seed: int,
  split: str,
  index: int,
  models_per_category: int,
  depth_noise: bool = False,
  attempt: int = 0,
  camera: raster.Camera = raster.CAMERA25,
  hard: hard_lib.HardParams | None = None,
) -> render.Frame:
  """Samples and renders image `index` of `split` ('train' or 'val').

  Every draw comes from RNGs seeded by (seed, split, index, attempt), the scene folder
  (seed, split, index // 10) and the models' own seeds, so the output does not depend on which
  process renders it or in what order. With `hard`, extra occluders join the scene from their
  own RNG stream (seed, 5, split, index, attempt): every other draw is the standard split's.
  """
  if split not in SPLIT_CODES:
    raise ValueError(f"split must be one of {sorted(SPLIT_CODES)}, got {split!r}")
  rng = np.random.default_rng([seed, 2, SPLIT_CODES[split], index, attempt])
  table, texture = scene_table(seed, split, index // IMAGES_PER_SCENE)

  models, scales, rot_w, looks, ids = [], [], [], [], []
  for cat in rng.integers(0, len(shapes.CATEGORIES), int(rng.integers(1, 5))):
    cat = int(cat)
    models.append(get_model(seed, split, cat, int(rng.integers(0, models_per_category))))
    scales.append(rng.uniform(*shapes.METRIC_DIAGONAL[shapes.CATEGORIES[cat]]))
    rot_w.append(_orientation(rng, cat))
    looks.append(appearance.sample_look(cat, rng))
    ids.append(len(ids) + 1)
  num_objects = len(ids)
  for _ in range(rng.choice(3, p=[0.5, 0.3, 0.2])):
    models.append(get_distractor(int(rng.integers(0, NUM_DISTRACTORS))))
    scales.append(rng.uniform(0.05, 0.2))
    rot_w.append(rotations.axis_rotation("y", rng.uniform(0, 2 * np.pi)))
    look = appearance.sample_look(0, rng)
    looks.append(look._replace(pattern=np.zeros_like(look.pattern)))
    ids.append(0)

  # Rest everything on the table: lowest vertex at y = 0, footprint discs for the layout.
  world = [s * m.mesh.vertices @ r.T for m, s, r in zip(models, scales, rot_w)]
  centres = [0.5 * (v[:, [0, 2]].min(0) + v[:, [0, 2]].max(0)) for v in world]
  radii = [float(np.max(np.linalg.norm(v[:, [0, 2]] - c, axis=1))) for v, c in zip(world, centres)]
  xz = _layout(rng, radii)
  t_world = [
    np.array([p[0] - c[0], -v[:, 1].min(), p[1] - c[1]]) for p, c, v in zip(xz, centres, world)
  ]

  obj_xz = xz[:num_objects]
  target = np.array([obj_xz[:, 0].mean(), rng.uniform(0.0, 0.08), obj_xz[:, 1].mean()])
  target[[0, 2]] += rng.uniform(-0.05, 0.05, 2)
  extent = max(np.linalg.norm(p - target[[0, 2]]) + r for p, r in zip(obj_xz, radii))
  elevation = np.deg2rad(rng.uniform(25, 80))
  azimuth = rng.uniform(0, 2 * np.pi)
  # Close enough that the group roughly fills the view (some truncation is fine), and biased to
  # close views so that objects get REAL275-like pixel sizes.
  d_min = min(max(0.5, 0.45 * extent / np.tan(np.deg2rad(22))), 1.5)
  distance = d_min + (1.5 - d_min) * rng.random() ** 2.5
  eye = target + distance * np.array(
    [np.cos(elevation) * np.sin(azimuth), np.sin(elevation), np.cos(elevation) * np.cos(azimuth)]
  )
  r_wc = _look_at(eye, target, np.deg2rad(rng.uniform(-8, 8)))
  light_el, light_az = np.deg2rad(rng.uniform(30, 85)), rng.uniform(0, 2 * np.pi)
  light_w = np.array(
    [np.cos(light_el) * np.sin(light_az), np.sin(light_el), np.cos(light_el) * np.cos(light_az)]
  )
  light = appearance.Light(
    r_wc @ light_w,
    rng.uniform(0.6, 1.0) * (1 + rng.uniform(-0.08, 0.08, 3)),
    float(rng.uniform(0.25, 0.5)),
  )
  view = render.View(r_wc, eye, target[[0, 2]] + rng.uniform(-0.2, 0.2, 2), light)
  if hard is not None:
    occ_rng = np.random.default_rng([seed, 5, SPLIT_CODES[split], index, attempt])
    heights = [float(np.ptp(v[:, 1])) for v in world[:num_objects]]
    placed = _occluders(occ_rng, hard, xz, radii, heights, num_objects, eye)
    for model, scale, rot, look, t in placed:
      models.append(model)
      scales.append(scale)
      rot_w.append(rot)
      looks.append(look)
      ids.append(0)
      t_world.append(t)

  instances = [
    render.Instance(i, m, float(s), r_wc @ r, r_wc @ (t - eye), look)
    for i, m, s, r, t, look in zip(ids, models, scales, rot_w, t_world, looks)
  ]
  return render.render(instances, view, table, texture, rng, depth_noise, camera)
