"""The hard split (`--difficulty hard`): REAL275-like sensor depth and imperfect detections.

Applied to a rendered frame after its ground truth is taken, so labels, `_mask.png` and
`_coord.png` stay exact; only what a method sees is degraded:

* Depth, as a structured-light (Kinect-like) sensor returns it: Gaussian noise whose std grows
  with the square of the range, sigma(z) = sigma0 + k z^2 (the quadratic model of Khoshelham &
  Elberink, "Accuracy and resolution of Kinect depth data", Sensors 2012, who report ~4 cm at
  5 m; here 1 mm + 2 mm/m^2, about 2 mm at REAL275's 0.7 m); holes in a band along depth
  discontinuities (the projector's shadow and mixed pixels), at grazing angles (normals from
  the depth map itself), on dark (low-albedo, IR-absorbing) and glossy (glass, screen) pixels,
  as random blobs and as isolated speckle.
* Detections: every segmentation-results mask is eroded, dilated, or bleeds into a neighbouring
  instance, by an amount drawn so that its IoU with the ground-truth mask is uniform in
  `mask_iou`: Mask R-CNN's typical failures on REAL275 (cut-off thin parts, masks that spill
  over onto the table or the next object). Boxes follow the corrupted masks.
* More occlusion: boards (boxes standing up) stand between the camera and the objects, sized to
  hide part of an object (placed by `scene`), drawn from their own RNG stream so that the rest
  of the scene is the standard split's.
"""

from typing import NamedTuple

import cv2
import numpy as np

from sphere_jax.geometry import camera as geometry_camera
from sphere_jax.synthetic import raster

DIFFICULTIES = ("standard", "hard")


class HardParams(NamedTuple):
  noise_sigma0: float = 0.001  # metres
  noise_k: float = 0.002  # metres per metre^2
  edge_jump: tuple[float, float] = (0.015, 0.02)  # a jump > a + b z metres is an edge
  edge_band: int = 1  # pixels each side of an edge
  edge_hole_prob: float = 0.7
  grazing_cos: float = 0.25  # |cos(normal, ray)| below this: no return (beyond ~75 degrees)
  dark_luminance: float = 40.0  # of 255: darker pixels are dark to the IR projector
  dark_hole_prob: float = 0.5
  glossy_hole_prob: float = 0.6
  speckle_prob: float = 0.005
  blobs_per_image: float = 4.0  # Poisson mean
  blob_axes: tuple[int, int] = (3, 25)  # pixels
  mask_iou: tuple[float, float] = (0.6, 0.9)  # IoU of a detection's mask with the GT mask
  mask_modes: tuple[float, float, float] = (0.3, 0.3, 0.4)  # erode, dilate, bleed
  bleed_radius: float = 30.0  # pixels: how far a mask reaches into a neighbour
  occluders: tuple[int, int] = (2, 4)  # extra occluders tried per image (inclusive)
  occluder_cover: tuple[float, float] = (0.3, 0.8)  # fraction of the object's seen height hidden
  occluder_width: tuple[float, float] = (0.6, 1.4)  # times the object's footprint diameter
  occluder_thickness: tuple[float, float] = (0.02, 0.06)  # metres
  occluder_max_height: float = 0.4  # metres

  def sigma(self, z: np.ndarray) -> np.ndarray:
    """Depth noise std (metres) at range z (metres)."""
    return self.noise_sigma0 + self.noise_k * np.square(z)

  def to_json(self) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in self._asdict().items()}


HARD = HardParams()


def check_difficulty(difficulty: str) -> str:
  if difficulty not in DIFFICULTIES:
    raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {difficulty!r}")
  return difficulty


def _grazing_cos(depth: np.ndarray, camera: raster.Camera, step: int = 3) -> np.ndarray:
  """|cos| between the surface normal (from depth differences `step` pixels apart) and the ray.

  A wide stencil: at 1 mm depth quantisation, neighbouring pixels' differences would be noise.
  Pixels without valid depth around them get 1 (never a grazing hole).
  """
  h, w = depth.shape
  v, u = np.mgrid[0:h, 0:w]
  rays = geometry_camera.backproject(v, u, 1.0, (camera.fx, camera.fy, camera.cx, camera.cy))
  points = depth[..., None] * rays
  pad = np.pad(points, ((step, step), (step, step), (0, 0)), mode="edge")
  dx = pad[step:-step, 2 * step :] - pad[step:-step, : -2 * step]
  dy = pad[2 * step :, step:-step] - pad[: -2 * step, step:-step]
  normal = np.cross(dx, dy)
  norm = np.linalg.norm(normal, axis=-1) * np.linalg.norm(rays, axis=-1)
  cos = np.abs(np.sum(normal * rays, -1)) / np.where(norm > 0, norm, 1.0)
  return np.where(norm > 0, cos, 1.0)


def depth_edges(depth: np.ndarray, params: HardParams = HARD) -> np.ndarray:
  """(H, W) bool: within `edge_band` pixels of a depth jump (or of a valid/invalid border)."""
  a, b = params.edge_jump
  pad = np.pad(depth, 1, mode="edge")
  jump = np.zeros(depth.shape, bool)
  for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
    neighbour = pad[dy : dy + depth.shape[0], dx : dx + depth.shape[1]]
    jump |= np.abs(neighbour - depth) > a + b * np.maximum(depth, neighbour)
  size = 2 * params.edge_band + 1
  return cv2.dilate(jump.astype(np.uint8), np.ones((size, size), np.uint8)).astype(bool)


class DepthCorruption(NamedTuple):
  depth: np.ndarray  # (H, W) float64 metres, 0 invalid
  holes: dict[str, np.ndarray]  # cause -> (H, W) bool pixels it removed (causes overlap)


def corrupt_depth(
  depth: np.ndarray,
  rgb: np.ndarray,
  glossy: np.ndarray,
  rng: np.random.Generator,
  params: HardParams = HARD,
  camera: raster.Camera = raster.CAMERA25,
) -> DepthCorruption:
  """Sensor-like copy of a metric depth map (0 = invalid stays invalid).

  Args:
    depth: (H, W) float metres, 0 where invalid.
    rgb: (H, W, 3) uint8 colour (dark pixels lose depth).
    glossy: (H, W) bool glass / screen pixels.
    rng: the image's generator.
  """
  depth = np.asarray(depth, np.float64)
  valid = depth > 0
  shape = depth.shape
  luminance = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
  holes = {
    "edge": depth_edges(depth, params) & (rng.random(shape) < params.edge_hole_prob),
    "grazing": _grazing_cos(depth, camera) < params.grazing_cos,
    "dark": (luminance < params.dark_luminance) & (rng.random(shape) < params.dark_hole_prob),
    "glossy": glossy & (rng.random(shape) < params.glossy_hole_prob),
    "speckle": rng.random(shape) < params.speckle_prob,
  }
  blobs = np.zeros(shape, np.uint8)
  lo, hi = params.blob_axes
  for _ in range(rng.poisson(params.blobs_per_image)):
    centre = (int(rng.integers(0, shape[1])), int(rng.integers(0, shape[0])))
    axes = (int(rng.integers(lo, hi + 1)), int(rng.integers(lo, hi + 1)))
    cv2.ellipse(blobs, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
  holes["blob"] = blobs.astype(bool)
  noisy = depth + rng.standard_normal(shape) * params.sigma(depth)
  lost = np.logical_or.reduce(list(holes.values()))
  out = np.where(valid & ~lost, np.maximum(noisy, 0.0), 0.0)
  return DepthCorruption(out, {k: v & valid for k, v in holes.items()})


def _smallest(candidates: np.ndarray, key: np.ndarray, count: int) -> np.ndarray:
  """(H, W) bool: the `count` candidate pixels of smallest key."""
  flat = np.flatnonzero(candidates)
  out = np.zeros(candidates.shape, bool)
  if count <= 0 or flat.size == 0:
    return out
  order = np.argsort(key.reshape(-1)[flat], kind="stable")
  out.reshape(-1)[flat[order[:count]]] = True
  return out


def corrupt_mask(
  mask: np.ndarray, others: np.ndarray, mode: str, iou: float, bleed_radius: float = 30.0
) -> np.ndarray:
  """A copy of `mask` eroded / dilated / bled into `others` to IoU `iou` with the original.

  Erosion keeps the pixels deepest inside (distance transform), so IoU = kept / |mask|; dilation
  and bleeding add the nearest outside pixels, IoU = |mask| / (|mask| + added). Bleeding takes
  pixels of other instances (`others`) within `bleed_radius` pixels first, then background
  ones. Distance ties (many pixels share a distance) are broken by the distance to the mask's
  centroid, so the boundary moves evenly instead of in raster order. Pixel counts are rounded:
  the IoU is exact up to one pixel.

  Args:
    mask: (H, W) bool ground-truth mask (non-empty).
    others: (H, W) bool pixels of the other instances.
    mode: 'erode' | 'dilate' | 'bleed'.
    iou: target IoU in (0, 1].
    bleed_radius: pixels.
  """
  n = int(mask.sum())
  if n == 0:
    raise ValueError("corrupt_mask: empty mask")
  if not 0.0 < iou <= 1.0:
    raise ValueError(f"corrupt_mask: iou must be in (0, 1], got {iou}")
  rows, cols = np.nonzero(mask)
  v, u = np.indices(mask.shape)
  tie = 1e-4 * np.hypot(v - rows.mean(), u - cols.mean()) / max(mask.shape)
  m8 = mask.astype(np.uint8)
  if mode == "erode":
    inside = cv2.distanceTransform(m8, cv2.DIST_L2, 5)
    return _smallest(mask, tie - inside, max(1, int(round(iou * n))))  # the deepest pixels
  outside = cv2.distanceTransform(1 - m8, cv2.DIST_L2, 5) + tie
  add = int(round(n / iou - n))
  if mode == "dilate":
    return mask | _smallest(~mask, outside, add)
  if mode != "bleed":
    raise ValueError(f"corrupt_mask: mode must be erode, dilate or bleed, got {mode!r}")
  grown = mask | _smallest(others & ~mask & (outside <= bleed_radius), outside, add)
  return grown | _smallest(~grown, outside, add - int(grown.sum() - n))


class MaskCorruption(NamedTuple):
  masks: np.ndarray  # (H, W, n) bool
  modes: list[str]
  target_iou: np.ndarray  # (n,)


def corrupt_masks(
  masks: np.ndarray, instance_map: np.ndarray, rng: np.random.Generator, params: HardParams = HARD
) -> MaskCorruption:
  """Imperfect detections for the (H, W, n) GT masks of an image (instance_map: ids, 255 bg)."""
  out = np.zeros_like(masks)
  modes, ious = [], []
  foreground = instance_map != 255
  for k in range(masks.shape[-1]):
    mode = str(rng.choice(["erode", "dilate", "bleed"], p=params.mask_modes))
    iou = float(rng.uniform(*params.mask_iou))
    others = foreground & ~masks[..., k]
    out[..., k] = corrupt_mask(masks[..., k], others, mode, iou, params.bleed_radius)
    modes.append(mode)
    ious.append(iou)
  return MaskCorruption(out, modes, np.array(ious))


def bbox_of(mask: np.ndarray) -> list[int]:
  """[y1, x1, y2, x2] (exclusive ends) of a non-empty mask, as the labels' boxes."""
  rows = np.nonzero(mask.any(1))[0]
  cols = np.nonzero(mask.any(0))[0]
  return [int(rows[0]), int(cols[0]), int(rows[-1] + 1), int(cols[-1] + 1)]


def glossy_map(frame) -> np.ndarray:
  """(H, W) bool pixels of a frame on dark glossy parts (glass, screens) of its instances."""
  glossy = np.zeros(frame.mask.shape, bool)
  for inst in frame.instances:
    sel = (frame.mask == inst.inst_id) & (frame.part >= 0)
    glossy[sel] = inst.look.dark_glossy[frame.part[sel]]
  return glossy


def degrade(frame, annotation, rng: np.random.Generator, params: HardParams = HARD):
  """(frame with sensor-like depth, MaskCorruption of the annotation's masks).

  `frame` is a `render.Frame` and `annotation` its `labels.Annotation`, taken before: the
  ground truth does not see the corruption.
  """
  depth = corrupt_depth(frame.depth / 1000.0, frame.rgb, glossy_map(frame), rng, params).depth
  depth_mm = np.clip(depth * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
  detections = corrupt_masks(annotation.masks, frame.mask, rng, params)
  return frame._replace(depth=depth_mm), detections
