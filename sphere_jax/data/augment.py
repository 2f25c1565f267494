"""Training augmentation of one `Sample` (NumPy; runs in data workers).

What happens where (the paper's appendix cites VI-Net and AG-Pose; JiehongLin/VI-Net
`provider/dataset.py`, Leeiieeo/AG-Pose `provider/nocs_dataset.py`):

- Here, per sample, in this order (VI-Net's): point jitter N(0, 1 mm) clipped to +-5 mm
  (`jitter_points`); a pose perturbation of +-20 deg per Euler axis in the object frame, the
  points rotated with it about the object centre t (`perturb_rotation`); the y-symmetric
  canonicalisation of the ground-truth rotation of bottle/bowl/can-like categories
  (`canonicalize_symmetric`); colour jitter (`color_jitter`); then the predecessors' image
  noise (`rgb_noise.rgb_add_noise`: HSV scaling, blurs, pixel noise). Which steps run, and how
  strongly, is the `config.augment` section itself (`augment_train`'s `cfg`); the rotation
  matrices come from `sphere_jax.geometry.rotations`. The last two, the image steps, run here
  only with `augment.image_ops='host'`; with 'device' (the default) the train step does them
  on the accelerator (`device_augment.py`), with the same semantics and its own draws.
- NOT here, but in the jitted train step (`sphere_jax.train.step`), with jax.random: the
  rotation branch's normalisation noise p <- (p - t - dt) / |s| * ds, dt ~ U(+-0.02)^3 m,
  ds ~ U(0.8, 1.2) (`config.augment.translation` / `.scale`), and the t/s network's VI-Net
  mode 'ts' augmentation (`step.ts_inputs`: per-object-axis scale U(0.8, 1.2)^3 of points and
  size label, re-centring on the scaled centroid, a U(+-0.02)^3 m shift of points and
  translation label; `config.augment.ts_scale` / `.ts_shift`). Both networks see one sample
  here, and the per-axis scale distorts the shape, so it must reach the t/s network only.
- The crop image is not rotated or scaled with the points (neither do the predecessors); only
  the colour jitter and the image noise touch it, and through it the point colours.

Every function takes an explicit `np.random.Generator`; none mutates its input.
"""

from typing import NamedTuple

import cv2
import ml_collections
import numpy as np

from sphere_jax.config import default_config
from sphere_jax.data import rgb_noise
from sphere_jax.data.types import Sample
from sphere_jax.geometry import rotations

# torchvision `rgb_to_grayscale` weights (ITU-R 601-2 luma).
_GRAY_WEIGHTS = np.array([0.2989, 0.587, 0.114], np.float32)


def perturb_rotation(sample: Sample, rng: np.random.Generator, max_deg: float = 20.0) -> Sample:
  """Perturbs the pose in the object frame and rotates the points with it about t.

  VI-Net `random_rotate`: dR = Rx Ry Rz of angles ~ U(+-max_deg) each, R' = R dR, and
  p' = t + R' R^T (p - t), so every point keeps its object-frame coordinates:
  R'^T (p' - t) == R^T (p - t).
  """
  angles = np.deg2rad(rng.uniform(-max_deg, max_deg, size=3))
  rot = sample.rotation.astype(np.float64)
  new_rot = rot @ rotations.euler_to_matrix(angles, "xyz")
  t = sample.translation.astype(np.float64)
  local = (sample.points - t) @ rot  # rows are R^T (p - t)
  points = local @ new_rot.T + t
  return sample._replace(points=points.astype(np.float32), rotation=new_rot.astype(np.float32))


def jitter_points(
  sample: Sample, rng: np.random.Generator, sigma: float = 0.001, clip: float = 0.005
) -> Sample:
  """Adds clip(sigma N(0, 1), +-clip) metres to every coordinate (VI-Net / AG-Pose)."""
  noise = np.clip(sigma * rng.standard_normal(sample.points.shape), -clip, clip)
  return sample._replace(points=(sample.points + noise).astype(np.float32))


def canonicalize_symmetric(sample: Sample) -> Sample:
  """Replaces R by its canonical y-symmetric equivalent for symmetric categories.

  The target O_gt = R^T A is only unique under this choice (docs/decisions.md#the-model);
  `rotations.canonicalize_y_symmetric` is the choice, shared with the evaluation's targets.
  Points are unchanged: a rotation about the symmetry axis maps the object onto itself.
  """
  if not bool(sample.symmetric):
    return sample
  rotation = rotations.canonicalize_y_symmetric(sample.rotation)
  return sample._replace(rotation=rotation.astype(np.float32))


class ColorJitterParams(NamedTuple):
  """One draw of torchvision `ColorJitter.get_params`; a None factor leaves that step out."""

  order: tuple[int, ...]  # permutation of 0 brightness, 1 contrast, 2 saturation, 3 hue
  brightness: float | None
  contrast: float | None
  saturation: float | None
  hue: float | None


def sample_color_jitter(
  rng: np.random.Generator,
  brightness: float = 0.2,
  contrast: float = 0.2,
  saturation: float = 0.2,
  hue: float = 0.05,
) -> ColorJitterParams:
  """Draws factors as torchvision does: U(max(0, 1 - x), 1 + x), hue U(-h, h), random order."""
  if not 0.0 <= hue <= 0.5:
    raise ValueError(f"hue jitter must be in [0, 0.5], got {hue}")
  for name, x in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
    if x < 0:
      raise ValueError(f"{name} jitter must be >= 0, got {x}")
  order = tuple(int(i) for i in rng.permutation(4))

  def factor(x):
    return None if x == 0 else float(rng.uniform(max(0.0, 1.0 - x), 1.0 + x))

  b, c, s = factor(brightness), factor(contrast), factor(saturation)
  h = None if hue == 0 else float(rng.uniform(-hue, hue))
  return ColorJitterParams(order, b, c, s, h)


def _gray(x: np.ndarray) -> np.ndarray:
  return x @ _GRAY_WEIGHTS


def _shift_hue(x: np.ndarray, hue: float) -> np.ndarray:
  flat = np.ascontiguousarray(x.reshape(-1, 1, 3), np.float32)
  hsv = cv2.cvtColor(flat, cv2.COLOR_RGB2HSV)  # float input: H in [0, 360), S, V in [0, 1]
  hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * hue, 360.0)
  return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).reshape(x.shape)


def apply_color_jitter(
  image: np.ndarray, colors: np.ndarray, params: ColorJitterParams
) -> tuple[np.ndarray, np.ndarray]:
  """Applies one jitter draw to the crop and to the point colours alike.

  Every step is a per-pixel map given global factors, so the points get exactly the map the
  image gets. The one image-dependent quantity, contrast's grey mean, is taken from the crop
  (at its stage in the order) and reused for the points.

  Args:
    image: (S, S, 3) float32 RGB in [0, 1].
    colors: (N, 3) float32 RGB in [0, 1].
    params: from `sample_color_jitter`.

  Returns:
    (image, colors), float32 in [0, 1].
  """
  image, colors = image.astype(np.float32), colors.astype(np.float32)
  for step in params.order:
    if step == 0 and params.brightness is not None:
      image = np.clip(image * params.brightness, 0.0, 1.0)
      colors = np.clip(colors * params.brightness, 0.0, 1.0)
    elif step == 1 and params.contrast is not None:
      mean = float(_gray(image).mean())
      f = params.contrast
      image = np.clip(f * image + (1.0 - f) * mean, 0.0, 1.0)
      colors = np.clip(f * colors + (1.0 - f) * mean, 0.0, 1.0)
    elif step == 2 and params.saturation is not None:
      f = params.saturation
      image = np.clip(f * image + (1.0 - f) * _gray(image)[..., None], 0.0, 1.0)
      colors = np.clip(f * colors + (1.0 - f) * _gray(colors)[..., None], 0.0, 1.0)
    elif step == 3 and params.hue is not None:
      image = np.clip(_shift_hue(image, params.hue), 0.0, 1.0)
      colors = np.clip(_shift_hue(colors, params.hue), 0.0, 1.0)
  return image, colors


def color_jitter(
  image: np.ndarray,
  colors: np.ndarray,
  rng: np.random.Generator,
  brightness: float = 0.2,
  contrast: float = 0.2,
  saturation: float = 0.2,
  hue: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
  """torchvision `ColorJitter` semantics, one draw shared by the crop and the point colours.

  Approximations to the reference (PIL images in VI-Net/AG-Pose): we work in float and round the
  image to uint8 once at the end (PIL rounds after every step), contrast blends towards the float
  grey mean (PIL: the mean rounded to an integer), and VI-Net jitters the full-resolution crop
  before resizing where we jitter the resized crop (the grey mean differs only by resampling).

  Args:
    image: (S, S, 3) uint8 RGB crop.
    colors: (N, 3) float RGB in [0, 1] of the points.
    rng: randomness of the draw.
    brightness, contrast, saturation: factor ranges U(max(0, 1 - x), 1 + x); 0 turns one off.
    hue: hue shift U(-h, h) of a full turn, h in [0, 0.5]; 0 turns it off.

  Returns:
    (image (S, S, 3) uint8, colors (N, 3) float32 in [0, 1]).
  """
  params = sample_color_jitter(rng, brightness, contrast, saturation, hue)
  out_image, out_colors = apply_color_jitter(image.astype(np.float32) / 255.0, colors, params)
  out_image = np.clip(np.rint(out_image * 255.0), 0, 255).astype(np.uint8)
  return out_image, out_colors


# Which training images get `rgb_noise.rgb_add_noise`: every one (AG-Pose), the rendered
# CAMERA ones only (VI-Net), none.
RGB_NOISE_MODES = ("all", "synthetic", "none")
# Where the image steps (colour jitter, image noise) run: the train step (device_augment.py)
# or here. A hand-built section without the field: here, as before the field existed.
IMAGE_OPS = ("device", "host")


def host_image_ops(cfg: ml_collections.ConfigDict) -> bool:
  """Whether `augment_train` runs the image steps (`cfg.image_ops == 'host'`)."""
  where = cfg.get("image_ops", "host")
  if where not in IMAGE_OPS:
    raise ValueError(f"augment.image_ops={where!r}: choose one of {', '.join(IMAGE_OPS)}")
  return where == "host"


def augment_train(
  sample: Sample,
  rng: np.random.Generator,
  cfg: ml_collections.ConfigDict | None = None,
  synthetic: bool = True,
) -> Sample:
  """All per-sample training augmentation, in VI-Net's order (see the module docstring).

  Args:
    sample: from `sample_instance`.
    rng: the only randomness.
    cfg: the `config.augment` section, already validated when the config was loaded; reads
      `rotation_deg`, `point_jitter`, `canonicalize`, `image_ops`, `color_jitter` and
      `rgb_noise` (0 or all zeros turns a step off; `image_ops='device'` leaves the last two
      to the train step). `translation`, `scale`, `ts_scale` and `ts_shift` are the train
      step's and are not read here. None: the defaults (the paper's).
    synthetic: the sample comes from a rendered (CAMERA) image; `cfg.rgb_noise='synthetic'`
      adds the image noise to those only (VI-Net).

  Returns:
    The augmented sample.
  """
  if cfg is None:
    cfg = default_config().augment
  if cfg.point_jitter > 0:
    sample = jitter_points(sample, rng, sigma=cfg.point_jitter, clip=5.0 * cfg.point_jitter)
  if cfg.rotation_deg > 0:
    sample = perturb_rotation(sample, rng, max_deg=cfg.rotation_deg)
  if cfg.canonicalize:
    sample = canonicalize_symmetric(sample)
  if cfg.rgb_noise not in RGB_NOISE_MODES:  # never a silent "no noise" for a typo
    raise ValueError(
      f"augment.rgb_noise={cfg.rgb_noise!r}: choose one of {', '.join(RGB_NOISE_MODES)}"
    )
  if not host_image_ops(cfg):  # the train step draws and applies them (device_augment.py)
    return sample
  if any(cfg.color_jitter):
    image, rgb = color_jitter(sample.image, sample.rgb, rng, *cfg.color_jitter)
    sample = sample._replace(image=image, rgb=rgb)
  if cfg.rgb_noise == "all" or (cfg.rgb_noise == "synthetic" and synthetic):
    image, rgb = rgb_noise.rgb_add_noise(sample.image, sample.rgb, sample.pixel_index, rng)
    sample = sample._replace(image=image, rgb=rgb)
  return sample
