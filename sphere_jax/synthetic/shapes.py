"""Procedural models of the six NOCS categories, with intra-class shape variation.

Canonical (NOCS) frame of every model, as in NOCS/ShapeNet: y up; the tight axis-aligned box
of the normalised model is centred at the origin and has diagonal 1, so NOCS = vertex + 0.5
lies in [0, 1]^3. Category conventions (chosen here, documented for the readers):

  bottle, bowl, can   rotationally symmetric about +y (opening / cap at +y).
  mug                 body symmetric about +y, the handle at +x, centred in the z = 0 plane (the
                      mug is mirror-symmetric about the xy-plane, as the NOCS mugs are).
  camera              lens axis along +z (the front faces +z), body width along x.
  laptop              hinge along x at the back (-z), base at the bottom, the open lid rising at
                      the back; the screen and keyboard face the user at +z.

Material slots ("parts") per category, used by `appearance` and for the mug handle visibility:
bottle 0 body 1 cap; bowl 0 outside 1 inside; camera 0 body 1 lens barrel and controls 2 lens
glass 3 grip; can 0 wall 1 metal ends; laptop 0 shell 1 keyboard 2 screen 3 touchpad;
mug 0 body 1 handle 2 inside.
"""

from typing import NamedTuple

import numpy as np

from sphere_jax.geometry import rotations
from sphere_jax.synthetic import mesh as mesh_lib

CATEGORIES = ("bottle", "bowl", "camera", "can", "laptop", "mug")  # class id = index + 1
SYNSETS = ("02876657", "02880940", "02942699", "02946921", "03642806", "03797390")  # ShapeNet
SYMMETRIC = (True, True, False, True, False, False)
MUG_HANDLE_PART = 1
# Metric diagonal of the tight box (metres), sampled per instance: REAL275-like sizes.
METRIC_DIAGONAL = {
  "bottle": (0.20, 0.36),
  "bowl": (0.13, 0.24),
  "camera": (0.12, 0.22),
  "can": (0.11, 0.20),
  "laptop": (0.36, 0.52),
  "mug": (0.11, 0.18),
}


class Model(NamedTuple):
  """One NOCS-normalised model: vertices are NOCS - 0.5 (tight box centred, diagonal 1)."""

  name: str
  category: int  # 0-based
  mesh: mesh_lib.Mesh
  normals: np.ndarray  # (V, 3) unit vertex normals
  size: np.ndarray  # (3,) float64 tight box dimensions, norm 1


def _smoothstep(s):
  return s * s * (3 - 2 * s)


def _bottle(rng: np.random.Generator) -> mesh_lib.Mesh:
  radius = 1.0
  total = rng.uniform(4.5, 9.0)
  neck_r = rng.uniform(0.28, 0.5)
  shoulder = rng.uniform(0.3, 1.6)
  neck = rng.uniform(0.3, 2.2)
  cap_h = rng.uniform(0.25, 0.7) if rng.random() < 0.85 else 0.0
  body = max(total - shoulder - neck - cap_h, 1.5)
  waist = rng.uniform(0.0, 0.12) if rng.random() < 0.4 else 0.0
  chamfer = rng.uniform(0.04, 0.15)
  sharp = rng.uniform(0.6, 1.6)  # shoulder curve exponent: < 1 round, > 1 steep
  ys = np.linspace(chamfer, body, 16)
  r_body = radius * (1 - waist * np.sin(np.pi * (ys - chamfer) / (body - chamfer)) ** 2)
  s = np.linspace(0, 1, 14)[1:]
  r_sh = radius + (neck_r - radius) * _smoothstep(s) ** sharp
  y_sh = body + shoulder * s
  y_neck = np.linspace(body + shoulder, body + shoulder + neck, 4)[1:]
  top = body + shoulder + neck
  wall = np.concatenate(
    [
      np.stack([r_body, ys], 1),
      np.stack([r_sh, y_sh], 1),
      np.stack([np.full(3, neck_r), y_neck], 1),
    ]
  )
  strips = [
    np.array([[0.0, 0.0], [radius - chamfer, 0.0]]),
    np.array([[radius - chamfer, 0.0], [radius, chamfer]]),
    wall,
  ]
  parts = [0, 0, 0]
  lip = neck_r * rng.uniform(1.05, 1.2)
  if cap_h > 0:
    cap_r = neck_r * rng.uniform(1.08, 1.3)
    strips += [
      np.array([[neck_r, top], [cap_r, top]]),
      np.array([[cap_r, top], [cap_r, top + cap_h]]),
      np.array([[cap_r, top + cap_h], [0.0, top + cap_h]]),
    ]
    parts += [1, 1, 1]
  else:
    lip_h = 0.08 * neck_r + 0.05
    strips += [
      np.array([[neck_r, top], [lip, top], [lip, top + lip_h]]),
      np.array([[lip, top + lip_h], [0.0, top + lip_h]]),
    ]
    parts += [0, 0]
  return mesh_lib.lathe(strips, parts, segments=40)


def _bowl(rng: np.random.Generator) -> mesh_lib.Mesh:
  rim = 1.0
  depth = rng.uniform(0.3, 0.75)
  base = rng.uniform(0.3, 0.6)
  flare = rng.uniform(0.45, 2.0)  # wall exponent: < 1 rounded, > 1 flared
  thick = rng.uniform(0.03, 0.07)
  foot = rng.uniform(0.0, 0.07)
  t = np.linspace(0, 1, 14)
  r_out = base + (rim - base) * t**flare
  y_out = foot + (depth - foot) * t
  inner_base = max(base - 1.5 * thick, 0.1)
  r_in = inner_base + (rim - thick - inner_base) * t**flare
  y_in = foot + thick + (depth - foot - thick) * t
  lip = np.linspace(0, np.pi, 6)
  lip_r = rim - 0.5 * thick + 0.5 * thick * np.cos(lip)
  lip_y = depth + 0.5 * thick * np.sin(lip)
  strips = [np.array([[0.0, 0.0], [base * 0.85, 0.0]])]
  if foot > 0:
    strips.append(np.array([[base * 0.85, 0.0], [base, foot]]))
  else:
    strips.append(np.array([[base * 0.85, 0.0], [base, 0.0]]))
  strips += [
    np.stack([r_out, y_out], 1),
    np.stack([lip_r, lip_y], 1),
    np.stack([r_in[::-1], y_in[::-1]], 1),
    np.array([[inner_base, foot + thick], [0.0, foot + thick]]),
  ]
  return mesh_lib.lathe(strips, [0, 0, 0, 0, 1, 1], segments=48)


def _can(rng: np.random.Generator) -> mesh_lib.Mesh:
  radius = 1.0
  height = rng.uniform(1.2, 4.5)
  neck = rng.uniform(0.05, 0.35) * min(height / 3, 1.0)
  top_r = radius * rng.uniform(0.78, 0.95)
  foot_r = radius * rng.uniform(0.75, 0.92)
  dome = rng.uniform(0.05, 0.2)
  chamfer = rng.uniform(0.05, 0.15)
  rim = 0.05
  strips = [
    np.array([[0.0, dome], [foot_r, 0.0]]),
    np.array([[foot_r, 0.0], [radius, chamfer]]),
    np.array([[radius, chamfer], [radius, height - neck - rim]]),
    np.array([[radius, height - neck - rim], [top_r, height - rim], [top_r, height]]),
    np.array([[top_r, height], [top_r - rim, height], [top_r - rim, height - 0.04]]),
    np.array([[top_r - rim, height - 0.04], [0.0, height - 0.04]]),
  ]
  return mesh_lib.lathe(strips, [1, 1, 0, 1, 1, 1], segments=48)


def _mug(rng: np.random.Generator) -> mesh_lib.Mesh:
  radius = 1.0
  height = rng.uniform(1.5, 2.9)
  top_r = radius * (1 + rng.uniform(-0.1, 0.2))
  bulge = rng.uniform(0.0, 0.08) if rng.random() < 0.4 else 0.0
  thick = rng.uniform(0.05, 0.1)
  bottom = rng.uniform(0.08, 0.2)
  chamfer = rng.uniform(0.03, 0.1)
  t = np.linspace(0, 1, 12)

  def outer(tt):
    return radius + (top_r - radius) * tt + bulge * np.sin(np.pi * tt)

  y_wall = chamfer + (height - chamfer) * t
  lip = np.linspace(0, np.pi, 5)
  strips = [
    np.array([[0.0, 0.0], [radius - chamfer, 0.0]]),
    np.array([[radius - chamfer, 0.0], [radius, chamfer]]),
    np.stack([outer(t), y_wall], 1),
    np.stack(
      [top_r - 0.5 * thick + 0.5 * thick * np.cos(lip), height + 0.5 * thick * np.sin(lip)], 1
    ),
    np.stack([outer(t[::-1]) - thick, bottom + (height - bottom) * t[::-1]], 1),
    np.array([[outer(0.0) - thick, bottom], [0.0, bottom]]),
  ]
  body = mesh_lib.lathe(strips, [0, 0, 0, 0, 2, 2], segments=48)

  # Handle at +x: a swept tube from the top attachment down to the bottom one, bulging outward.
  y_top = height * rng.uniform(0.72, 0.9)
  y_bot = height * rng.uniform(0.12, 0.45)
  reach = radius * rng.uniform(0.3, 0.9)
  square = rng.uniform(0.45, 1.4)  # < 1: boxy "ear", > 1: pointed loop
  skew = rng.uniform(-0.35, 0.35)  # moves the outer part of the loop up or down
  a = np.linspace(0, np.pi, 28)
  mid, half = 0.5 * (y_top + y_bot), 0.5 * (y_top - y_bot)
  attach = outer((np.array([y_top, y_bot]) - chamfer) / (height - chamfer)) - 0.5 * thick
  x = attach[0] + (attach[1] - attach[0]) * a / np.pi + reach * np.sin(a) ** square
  y = mid + half * np.cos(a) + skew * half * np.sin(a)
  curve = np.stack([x, y, np.zeros_like(x)], 1)
  in_plane = radius * rng.uniform(0.07, 0.14)
  normal = radius * rng.uniform(0.1, 0.25)
  handle = mesh_lib.tube(curve, in_plane, normal, part=MUG_HANDLE_PART)
  return mesh_lib.merge([body, handle])


def _camera(rng: np.random.Generator) -> mesh_lib.Mesh:
  width = 1.0
  height = rng.uniform(0.55, 0.8)
  depth = rng.uniform(0.28, 0.6)
  corner = rng.uniform(0.02, 0.15)
  parts = [mesh_lib.box([-0.5, -height / 2, -depth / 2], [0.5, height / 2, depth / 2], 0, corner)]
  # Lens along +z: a lathe of one to three barrel segments, the glass recessed at the front.
  lens_x = rng.uniform(-0.15, 0.15)
  lens_y = rng.uniform(-0.06, 0.04)
  r_max = 0.5 * height - abs(lens_y) - 0.03
  length = width * rng.uniform(0.08, 1.0)
  n_seg = rng.integers(1, 4)
  radii = np.clip(r_max * rng.uniform(0.55, 1.0, n_seg), 0.12, r_max)
  cuts = np.sort(rng.uniform(0, 1, n_seg - 1)) * length
  edges = np.concatenate([[0.0], cuts, [length]])
  profile = [np.array([[0.0, 0.0], [radii[0], 0.0]])]
  for k in range(n_seg):
    profile.append(np.array([[radii[k], edges[k]], [radii[k], edges[k + 1]]]))
    nxt = radii[k + 1] if k + 1 < n_seg else radii[k] * rng.uniform(0.7, 0.88)
    profile.append(np.array([[radii[k], edges[k + 1]], [nxt, edges[k + 1]]]))
  glass_r = profile[-1][-1, 0]
  recess = min(0.03, 0.5 * length)
  profile.append(np.array([[glass_r, length], [glass_r, length - recess]]))
  profile.append(np.array([[glass_r, length - recess], [0.0, length - recess + 0.01]]))
  lens_parts = [1] * (len(profile) - 2) + [1, 2]
  lens = mesh_lib.lathe(profile, lens_parts, segments=40)
  # lathe axis +y -> +z, the lens base sunk slightly into the front face.
  lens = mesh_lib.transform(
    lens, rotations.axis_rotation("x", np.pi / 2), [lens_x, lens_y, depth / 2 - 0.01]
  )
  parts.append(lens)
  if rng.random() < 0.6:  # viewfinder hump above the lens (SLR style)
    vw, vh, vd = rng.uniform(0.2, 0.35), rng.uniform(0.08, 0.2), depth * rng.uniform(0.5, 0.9)
    parts.append(
      mesh_lib.box(
        [lens_x - vw / 2, height / 2 - 0.02, -vd / 2],
        [lens_x + vw / 2, height / 2 + vh, vd / 2],
        0,
        0.02,
      )
    )
  if rng.random() < 0.7:  # hand grip on the -x side of the front face
    gw, gd = rng.uniform(0.12, 0.22), rng.uniform(0.06, 0.2)
    parts.append(
      mesh_lib.box(
        [-0.5, -height / 2, depth / 2 - 0.02],
        [-0.5 + gw, height / 2 * 0.85, depth / 2 + gd],
        3,
        0.04,
      )
    )
  # Shutter button on top at +x (a short vertical cylinder).
  br, bh = rng.uniform(0.03, 0.06), rng.uniform(0.02, 0.06)
  button = mesh_lib.lathe(
    [
      np.array([[0.0, 0.0], [br, 0.0]]),
      np.array([[br, 0.0], [br, bh]]),
      np.array([[br, bh], [0.0, bh]]),
    ],
    [1, 1, 1],
    segments=16,
  )
  bx = rng.uniform(0.25, 0.4)
  parts.append(mesh_lib.transform(button, np.eye(3), [bx, height / 2 - 0.01, 0.0]))
  return mesh_lib.merge(parts)


def _laptop(rng: np.random.Generator) -> mesh_lib.Mesh:
  depth = rng.uniform(0.62, 0.78)
  base_t = rng.uniform(0.025, 0.06)
  lid_t = rng.uniform(0.015, 0.035)
  angle = np.deg2rad(rng.uniform(65, 140))  # between the base and the open lid
  corner = rng.uniform(0.01, 0.05)
  # prism z-extrusion -> y-extrusion (lo/hi in x, z)
  flat = rotations.axis_rotation("x", -np.pi / 2)

  def slab(x0, x1, z0, z1, y0, y1, part, r=0.0):
    # A box in (x, -z) cross-section extruded along y; axis_rotation("x", -pi/2) maps (x, y, z) to
    # (x, z, -y), so the cross-section's second axis becomes -z and the extrusion axis y.
    m = mesh_lib.box([x0, -z1, y0], [x1, -z0, y1], part, r)
    return mesh_lib.transform(m, flat)

  base = slab(-0.5, 0.5, -depth / 2, depth / 2, 0.0, base_t, 0, corner)
  kb_front = depth / 2 - depth * rng.uniform(0.35, 0.48)
  keyboard = slab(-0.44, 0.44, -depth / 2 + 0.04, kb_front, base_t - 0.001, base_t + 0.003, 1)
  pad_w = rng.uniform(0.2, 0.35)
  pad = slab(
    -pad_w / 2, pad_w / 2, kb_front + 0.03, depth / 2 - 0.04, base_t - 0.001, base_t + 0.002, 3
  )
  # Lid closed on top of the base, screen on its underside; then opened about the hinge line
  # (y = base_t, z = -depth/2) by `angle` (axis_rotation("x", -angle) lifts the front edge).
  lid = slab(-0.5, 0.5, -depth / 2, depth / 2, base_t, base_t + lid_t, 0, corner)
  bezel = rng.uniform(0.02, 0.06)
  screen = slab(
    -0.5 + bezel,
    0.5 - bezel,
    -depth / 2 + 1.5 * bezel,
    depth / 2 - bezel,
    base_t - 0.003,
    base_t + 0.001,
    2,
  )
  hinge = np.array([0.0, base_t, -depth / 2])
  rot = rotations.axis_rotation("x", -angle)
  opened = [mesh_lib.transform(m, rot, hinge - rot @ hinge) for m in (lid, screen)]
  return mesh_lib.merge([base, keyboard, pad, *opened])


_BUILDERS = {
  "bottle": _bottle,
  "bowl": _bowl,
  "camera": _camera,
  "can": _can,
  "laptop": _laptop,
  "mug": _mug,
}


def normalise(mesh: mesh_lib.Mesh) -> tuple[mesh_lib.Mesh, np.ndarray]:
  """Centres the tight box at 0 and scales its diagonal to 1; returns (mesh, box size)."""
  lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
  diagonal = float(np.linalg.norm(hi - lo))
  vertices = (mesh.vertices - 0.5 * (lo + hi)) / diagonal
  return mesh._replace(vertices=vertices), (hi - lo) / diagonal


def model_name(seed: int, split: str, category: int, index: int) -> str:
  """Unique procedural model id (the `model_id` of `_meta.txt` and the obj_models keys)."""
  return f"syn{seed}_{split}_{CATEGORIES[category]}_{index:04d}"


def build_model(seed: int, split: str, category: int, index: int) -> Model:
  """Model `index` of a 0-based `category` in `split`, from its own seeded RNG.

  Train and val use disjoint RNG streams, so the test split's models are unseen in training
  (as CAMERA25's val models are held out).
  """
  if not 0 <= category < len(CATEGORIES):
    raise ValueError(f"category must be in [0, {len(CATEGORIES)}), got {category}")
  split_code = {"train": 0, "val": 1}[split]
  rng = np.random.default_rng([seed, 1, split_code, category, index])
  mesh, size = normalise(_BUILDERS[CATEGORIES[category]](rng))
  name = model_name(seed, split, category, index)
  return Model(name, category, mesh, mesh_lib.vertex_normals(mesh), size)


def model_points(model: Model, count: int = 1024, oversample: int = 2) -> np.ndarray:
  """(count, 3) float32 surface points of the normalised model (NOCS - 0.5), as SPD's shape_data:
  uniform surface samples thinned by farthest point sampling."""
  # Seeded by the name's bytes (Python's hash() is salted per process).
  rng = np.random.default_rng(list(model.name.encode()))
  dense = mesh_lib.sample_surface(model.mesh, count * oversample, rng)
  return dense[mesh_lib.farthest_point_sample(dense, count)].astype(np.float32)
