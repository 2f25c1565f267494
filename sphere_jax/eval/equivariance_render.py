"""Equivariance as a camera sees it: the same object rendered under rotated poses.

`sphere_jax.eval.equivariance` turns the normalised cloud and keeps the image; here the object
itself turns in the scene, so everything the model reads changes as in the real world: which
surface is visible, the depth samples, the colours under the light, the crop, the t/s estimate.
For an object posed R (object -> camera) and rendered again posed g R, an ideal estimator
gives R_hat(g R) = g R_hat(R); the figures are the angle between the two (the equivariance
error) and each prediction's angle to its ground truth.

The scene: one synthetic object (`sphere_jax/synthetic` shapes, looks and tables) in front of a
CAMERA25 camera looking down at 45 deg from 0.6 m, its centre held one half-diagonal above a
table, so no rotation pushes it through the table; the light, the exposure and the sensor
noise draws are the same in every render of the object. Rotations g, about the object's
centre in the camera frame:
  * 'yaw': about the table's normal (the training distribution's free axis: objects stand
    upright-ish, any yaw);
  * 'haar': Haar-random (upside-down objects included, far outside what the synthetic
    training set shows).
Angles follow the NOCS protocol: y-symmetric classes (bottle, bowl, can) compare y axes only.
"""

import numpy as np

from sphere_jax.geometry import rotations as geometry_rotations
from sphere_jax.synthetic import appearance, raster, render, scene, shapes
from sphere_jax.testing import so3

MODES = ("yaw", "haar")
_DISTANCE = 0.6  # metres from the camera to the object's centre
_ELEVATION = np.deg2rad(45.0)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
  """World (y up) -> OpenCV camera rotation, rows: camera x right, y down, z forward."""
  forward = (target - eye) / np.linalg.norm(target - eye)
  right = np.cross(forward, [0.0, 1.0, 0.0])
  right /= np.linalg.norm(right)
  return np.stack([right, np.cross(forward, right), forward])


class Setup:
  """One object's scene: everything but its rotation fixed by (seed, index)."""

  def __init__(self, seed: int, index: int):
    rng = np.random.default_rng([seed, 17, index])
    self.category = index % len(shapes.CATEGORIES)
    self.model = scene.get_model(seed, "val", self.category, index // len(shapes.CATEGORIES) % 3)
    name = shapes.CATEGORIES[self.category]
    self.symmetric = bool(shapes.SYMMETRIC[self.category])
    self.scale = float(rng.uniform(*shapes.METRIC_DIAGONAL[name]))
    self.look = appearance.sample_look(self.category, rng)
    self.table, self.texture = scene.scene_table(seed, "val", index)
    azimuth = rng.uniform(0, 2 * np.pi)
    centre = np.array([0.0, 0.5 * self.scale + 0.01, 0.0])  # clear of the table for any pose
    eye = centre + _DISTANCE * np.array(
      [
        np.cos(_ELEVATION) * np.sin(azimuth),
        np.sin(_ELEVATION),
        np.cos(_ELEVATION) * np.cos(azimuth),
      ]
    )
    self.r_wc = _look_at(eye, centre)
    light_w = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    light = appearance.Light(self.r_wc @ light_w, np.full(3, 0.8), 0.35)
    self.view = render.View(self.r_wc, eye, centre[[0, 2]], light)
    self.translation = self.r_wc @ (centre - eye)
    yaw = geometry_rotations.axis_rotation("y", rng.uniform(0, 2 * np.pi))
    self.rotation = self.r_wc @ yaw  # upright, any yaw: object -> camera
    self.noise_seed = [seed, 18, index]

  def up_turn(self, degrees: float) -> np.ndarray:
    """The camera-frame rotation by `degrees` about the table's normal."""
    return self.r_wc @ geometry_rotations.axis_rotation("y", np.deg2rad(degrees)) @ self.r_wc.T

  def render(self, rotation: np.ndarray) -> render.Frame:
    instance = render.Instance(1, self.model, self.scale, rotation, self.translation, self.look)
    rng = np.random.default_rng(self.noise_seed)  # the same exposure and noise every time
    return render.render([instance], self.view, self.table, self.texture, rng)


def _predict(predictor, setup: Setup, rotation: np.ndarray) -> np.ndarray | None:
  frame = setup.render(rotation)
  camera = raster.CAMERA25
  pose = predictor.predict(
    frame.rgb,
    frame.depth,
    (camera.fx, camera.fy, camera.cx, camera.cy),
    (frame.mask == 1)[None],
    np.array([setup.category]),
    symmetric=np.array([setup.symmetric]),
    depth_scale=0.001,
  )[0]
  return None if pose is None else np.asarray(pose.rotation, np.float64)


def _angle(a, b, symmetric: bool) -> float:
  return float(so3.axis_direction_angle(a, b) if symmetric else so3.rotation_angle(a, b))


def measure_renders(
  predictor,
  *,
  num_objects: int = 12,
  rotations_per_object: int = 4,
  mode: str = "yaw",
  seed: int = 0,
  progress=None,
) -> dict:
  """Records (equal-length lists) per (object, rotation): 'instance', 'category', 'symmetric',
  'turn_deg' (the angle of g), 'equivariance_deg' = angle(R_hat(g R), g R_hat(R)),
  'error_base_deg' = angle(R_hat(R), R), 'error_turned_deg' = angle(R_hat(g R), g R).
  Objects whose mask has too few depth pixels in a view are skipped (counted in 'skipped')."""
  if mode not in MODES:
    raise ValueError(f"render mode {mode!r}: choose one of {', '.join(MODES)}")
  records: dict[str, list] = {
    k: []
    for k in (
      "instance",
      "category",
      "symmetric",
      "turn_deg",
      "equivariance_deg",
      "error_base_deg",
      "error_turned_deg",
    )
  }
  skipped = 0
  for index in range(num_objects):
    setup = Setup(seed, index)
    rng = np.random.default_rng([seed, 19, index])
    base = _predict(predictor, setup, setup.rotation)
    if base is None:
      skipped += rotations_per_object
      continue
    for _ in range(rotations_per_object):
      if mode == "yaw":
        g = setup.up_turn(rng.uniform(-180, 180))
      else:
        g = so3.haar_rotations(1, int(rng.integers(2**31)))[0]
      turned_pose = g @ setup.rotation
      turned = _predict(predictor, setup, turned_pose)
      if turned is None:
        skipped += 1
        continue
      sym = setup.symmetric
      records["instance"].append(index)
      records["category"].append(setup.category)
      records["symmetric"].append(sym)
      records["turn_deg"].append(float(so3.rotation_angle(g)))
      records["equivariance_deg"].append(_angle(turned, g @ base, sym))
      records["error_base_deg"].append(_angle(base, setup.rotation, sym))
      records["error_turned_deg"].append(_angle(turned, turned_pose, sym))
    if progress is not None:
      progress(index + 1, num_objects)
  return {"mode": mode, "records": records, "skipped": skipped}
