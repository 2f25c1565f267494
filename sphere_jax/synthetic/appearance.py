"""Colours, procedural textures and shading of the objects and the table.

Object textures are functions of the object's own NOCS-frame coordinates, so they stick to the
surface under any pose: cylindrical (angle, height) patterns for the round categories, planar
ones for the boxy ones. Per-category palettes keep categories distinguishable (dark cameras
with glass lenses, grey/black laptops with dark keyboards and bright screens, metal can ends)
while base colours vary per instance. Shading is Lambert + Blinn-Phong under one directional
light and ambient, so RGB carries shape cues.
"""

from typing import NamedTuple

import numpy as np

from sphere_jax.synthetic.shapes import CATEGORIES

NUM_PARTS = 4
PLAIN, STRIPES_Y, STRIPES_ANGLE, CHECKER, LABEL, BLOTCH, DOTS, GRID = range(8)


class Look(NamedTuple):
  """Per-instance material: one entry per part (material slot)."""

  color: np.ndarray  # (P, 2, 3) float64 primary / secondary RGB in [0, 1]
  pattern: np.ndarray  # (P,) int
  freq: np.ndarray  # (P,) float: pattern repetitions across the object
  band: np.ndarray  # (P, 2) float: label band in normalised height [0, 1]
  waves: np.ndarray  # (3, 4) float: blotch noise plane waves (direction xyz, phase)
  specular: np.ndarray  # (P,) float
  shininess: np.ndarray  # (P,) float
  dark_glossy: np.ndarray  # (P,) bool: sensors lose depth here (glass, screens) under noise


def _hsv(h, s, v) -> np.ndarray:
  k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
  return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _random_color(rng, sat=(0.3, 0.95), val=(0.35, 0.95)) -> np.ndarray:
  return _hsv(rng.random(), rng.uniform(*sat), rng.uniform(*val))


def _grey(rng, lo, hi) -> np.ndarray:
  return np.full(3, rng.uniform(lo, hi)) + rng.uniform(-0.02, 0.02, 3)


def sample_look(category: int, rng: np.random.Generator) -> Look:
  """Draws an instance's material for a 0-based category."""
  name = CATEGORIES[category]
  color = np.stack([np.stack([_random_color(rng), _random_color(rng)]) for _ in range(NUM_PARTS)])
  pattern = rng.choice([PLAIN, STRIPES_Y, STRIPES_ANGLE, CHECKER, LABEL, BLOTCH, DOTS], NUM_PARTS)
  freq = rng.uniform(2.0, 9.0, NUM_PARTS).round()
  lo = rng.uniform(0.15, 0.45, NUM_PARTS)
  band = np.stack([lo, lo + rng.uniform(0.2, 0.45, NUM_PARTS)], 1)
  waves = np.concatenate([rng.normal(size=(3, 3)) * 6.0, rng.uniform(0, 2 * np.pi, (3, 1))], 1)
  specular = rng.uniform(0.05, 0.5, NUM_PARTS)
  shininess = rng.uniform(8.0, 60.0, NUM_PARTS)
  dark = np.zeros(NUM_PARTS, bool)
  if name == "bottle":
    pattern[0] = rng.choice([PLAIN, LABEL, LABEL, BLOTCH, STRIPES_Y])
    specular[0] = rng.uniform(0.3, 0.8)
    pattern[1] = PLAIN
  elif name == "bowl":
    pattern[1] = rng.choice([PLAIN, PLAIN, pattern[0]])
    color[1, 0] = color[0, 0] if rng.random() < 0.5 else _grey(rng, 0.75, 0.95)
  elif name == "can":
    pattern[0] = rng.choice([LABEL, LABEL, STRIPES_Y, BLOTCH, CHECKER, STRIPES_ANGLE])
    color[1] = np.stack([_grey(rng, 0.55, 0.85), _grey(rng, 0.3, 0.5)])
    pattern[1], specular[1], shininess[1] = PLAIN, 0.9, 80.0
  elif name == "mug":
    color[1] = color[0]  # the handle is the body's colour, ...
    pattern[1] = PLAIN  # ... untextured
    pattern[2] = PLAIN
    color[2, 0] = color[0, 0] if rng.random() < 0.4 else _grey(rng, 0.7, 0.95)
    specular[:] = rng.uniform(0.2, 0.6)
  elif name == "camera":
    body = _grey(rng, 0.05, 0.3) if rng.random() < 0.7 else _random_color(rng, val=(0.3, 0.8))
    color[0] = np.stack([body, body * 0.7])
    pattern[0] = rng.choice([PLAIN, BLOTCH])
    color[1] = np.stack([_grey(rng, 0.03, 0.15), _grey(rng, 0.4, 0.6)])
    pattern[1] = rng.choice([PLAIN, STRIPES_Y])
    freq[1] = rng.uniform(10, 30)
    color[2] = np.stack([np.array([0.05, 0.07, 0.12]), np.array([0.2, 0.15, 0.35])])
    pattern[2], specular[2], shininess[2] = BLOTCH, 1.0, 100.0
    color[3] = np.stack([_grey(rng, 0.02, 0.12), _grey(rng, 0.1, 0.2)])
    pattern[3] = BLOTCH
    dark[2] = True
  elif name == "laptop":
    shell = _grey(rng, 0.1, 0.85) if rng.random() < 0.8 else _random_color(rng, sat=(0.1, 0.5))
    color[0] = np.stack([shell, shell * 0.92])
    pattern[0] = PLAIN
    color[1] = np.stack([_grey(rng, 0.03, 0.15), _grey(rng, 0.25, 0.45)])
    pattern[1], freq[1] = GRID, rng.uniform(14, 18)
    color[2, 1] = color[2, 1] * rng.uniform(0.3, 1.0)
    pattern[2] = rng.choice([BLOTCH, STRIPES_Y, PLAIN])
    if pattern[2] == PLAIN:
      color[2, 0] = _grey(rng, 0.02, 0.1)
    specular[2], shininess[2] = 0.6, 80.0
    color[3] = np.stack([shell * 0.85, shell * 0.85])
    pattern[3] = PLAIN
    dark[2] = True
  return Look(color, pattern, freq, band, waves, specular, shininess, dark)


def _mix(c0, c1, t):
  return c0 + (c1 - c0) * t[:, None]


def object_albedo(look: Look, part: np.ndarray, v: np.ndarray) -> np.ndarray:
  """(N, 3) albedo at object-frame points.

  Args:
    look: the instance's material.
    part: (N,) material slot of each point.
    v: (N, 3) object-frame coordinates (NOCS - 0.5).
  """
  out = np.empty((len(v), 3))
  angle = np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi) + 0.5  # [0, 1] around y
  height = v[:, 1] + 0.5
  noise = np.mean(np.sin(v @ look.waves[:, :3].T + look.waves[:, 3]), axis=1)  # [-1, 1]
  for p in np.unique(part):
    sel = part == p
    c0, c1 = look.color[p]
    f = look.freq[p]
    a, h, n = angle[sel], height[sel], noise[sel]
    kind = look.pattern[p]
    if kind == STRIPES_Y:
      t = (np.sin(2 * np.pi * f * h) > 0.3).astype(np.float64)
    elif kind == STRIPES_ANGLE:
      t = (np.sin(2 * np.pi * f * a) > 0).astype(np.float64)
    elif kind == CHECKER:
      t = (np.sin(2 * np.pi * f * a) * np.sin(np.pi * f * h) > 0).astype(np.float64)
    elif kind == LABEL:
      lo, hi = look.band[p]
      inside = (h > lo) & (h < hi)
      # "Text" on one side of the label breaks the rotational look, as printed labels do.
      text = inside & (a > 0.3) & (a < 0.7) & (np.sin(2 * np.pi * 40 * h) > 0.2)
      text &= np.sin(2 * np.pi * 60 * a) > -0.3
      t = inside.astype(np.float64) - 0.6 * text
    elif kind == BLOTCH:
      t = np.clip(0.5 + 1.5 * n, 0.0, 1.0)
    elif kind == DOTS:
      da = (a * 2 * f) % 1.0 - 0.5
      dh = (h * f) % 1.0 - 0.5
      t = (da**2 + dh**2 < 0.09).astype(np.float64)
    elif kind == GRID:  # keys: a grid in the horizontal plane
      gx = np.abs((v[sel, 0] * f) % 1.0 - 0.5)
      gz = np.abs((v[sel, 2] * f) % 1.0 - 0.5)
      t = ((gx < 0.38) & (gz < 0.38)).astype(np.float64)
    else:
      t = np.zeros(len(a))
    col = _mix(c0, c1, t) * (1.0 + 0.06 * n[:, None])
    out[sel] = col
  return np.clip(out, 0.0, 1.0)


class TableLook(NamedTuple):
  kind: int  # 0 wood, 1 tiles, 2 cloth, 3 plain
  color: np.ndarray  # (2, 3)
  freq: float
  direction: np.ndarray  # (2,) grain / stripe direction in the table plane
  waves: np.ndarray  # (3, 3): noise plane waves (dx, dz, phase)
  floor: np.ndarray  # (3,) floor colour
  half_extent: np.ndarray  # (2,) table half sizes along world x and z (metres)


def sample_table(rng: np.random.Generator) -> TableLook:
  kind = int(rng.integers(0, 4))
  if kind == 0:
    base = _hsv(rng.uniform(0.05, 0.11), rng.uniform(0.4, 0.75), rng.uniform(0.35, 0.8))
    color = np.stack([base, base * rng.uniform(0.6, 0.85)])
  else:
    color = np.stack([_random_color(rng, sat=(0.0, 0.6)), _random_color(rng, sat=(0.0, 0.6))])
  ang = rng.uniform(0, np.pi)
  waves = np.concatenate([rng.normal(size=(3, 2)) * 4.0, rng.uniform(0, 2 * np.pi, (3, 1))], 1)
  return TableLook(
    kind,
    color,
    float(rng.uniform(3, 14)),
    np.array([np.cos(ang), np.sin(ang)]),
    waves,
    _grey(rng, 0.15, 0.5),
    rng.uniform(0.7, 1.4, 2),
  )


def table_albedo(look: TableLook, xz: np.ndarray) -> np.ndarray:
  """(N, 3) float32 table albedo at world points (x, z) on the table plane (float32 throughout:
  this runs on every background pixel)."""
  f32 = np.float32
  xz = xz.astype(f32, copy=False)
  noise = np.mean(np.sin(xz @ look.waves[:, :2].T.astype(f32) + look.waves[:, 2].astype(f32)), 1)
  d = look.direction.astype(f32)
  along = xz @ d
  across = xz @ np.array([-d[1], d[0]], f32)
  freq = f32(look.freq)
  if look.kind == 0:  # wood grain: wavy bands across the grain
    t = 0.5 + 0.5 * np.sin(
      f32(2 * np.pi) * freq * (across + f32(0.03) * np.sin(f32(9) * along) + f32(0.02) * noise)
    )
    t = t**3
  elif look.kind == 1:  # tiles with grout lines
    size = f32(0.06) * freq
    gu = np.abs((along / size) % 1 - f32(0.5))
    gv = np.abs((across / size) % 1 - f32(0.5))
    t = ((gu > 0.46) | (gv > 0.46)).astype(f32)
  elif look.kind == 2:  # coarse woven cloth
    t = np.sin(f32(2 * np.pi * 1.5) * freq * along) * np.sin(f32(2 * np.pi) * freq * across) > 0
    t = t.astype(f32) * f32(0.5)
  else:
    t = np.clip(0.5 + noise, 0, 1) * f32(0.3)
  c0, c1 = look.color.astype(f32)
  return np.clip((c0 + (c1 - c0) * t[:, None]) * (1 + f32(0.08) * noise[:, None]), 0, 1)


class Light(NamedTuple):
  direction: np.ndarray  # (3,) unit, camera frame, pointing from the surface to the light
  color: np.ndarray  # (3,)
  ambient: float


def shade(
  albedo: np.ndarray,
  normal: np.ndarray,
  point: np.ndarray,
  light: Light,
  specular: np.ndarray,
  shininess: np.ndarray,
) -> np.ndarray:
  """(N, 3) linear RGB: ambient + Lambert + Blinn-Phong, normals flipped to face the camera.

  Args:
    albedo: (N, 3); normal: (N, 3) unit; point: (N, 3) camera-frame position.
    light: the scene light; specular, shininess: (N,) per point.
  """
  view = -point / np.linalg.norm(point, axis=1, keepdims=True)
  flip = np.sum(normal * view, axis=1) < 0
  normal = np.where(flip[:, None], -normal, normal)
  diffuse = np.clip(normal @ light.direction, 0.0, None)
  half = light.direction + view
  half /= np.linalg.norm(half, axis=1, keepdims=True)
  spec = np.clip(np.sum(normal * half, axis=1), 0.0, None) ** shininess * (diffuse > 0)
  rgb = albedo * (light.ambient + diffuse[:, None] * light.color)
  return rgb + (specular * spec)[:, None] * light.color
