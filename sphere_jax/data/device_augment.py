"""Colour jitter and image noise of the training crops on the accelerator, inside the train step.

`augment.image_ops = "device"` (the default) moves the two image steps of `augment.augment_train`
out of the data workers: `train.step.train_step` calls `augment_batch` on every batch, jitted
with the model, batched over the (B, S, S, 3) crops and the (B, N, 3) point colours, each crop
and its points' colours with one draw (as on the host). Per example, in the host's order:

1. colour jitter, torchvision `ColorJitter` as `augment.color_jitter` has it (factors
   U(max(0, 1 - x), 1 + x), hue U(-h, h), the four steps in a random order, each clipped to
   [0, 1]; contrast blends towards the crop's grey mean, also for the points), the crop
   rounded to whole levels at the end;
2. `rgb_noise` (`device_rgb_noise.rgb_add_noise`, AG-Pose's) when `augment.rgb_noise='all'`.

dm-pix where it has the operation (grey levels, the hue shift); jnp where it does not:
dm-pix's brightness is additive and its contrast and saturation are TF's, not torchvision's
(for the noise's steps device_rgb_noise.py says which and why). The draws come from the step's
key (`augment_key`): reproducible, and a resumed run continues them. They are other numbers
than the host's NumPy draws, from the same distributions (tests/test_device_augment.py compares
the two). With every strength 0 and
`rgb_noise='none'` (the CPU default) nothing here runs and nothing is drawn: the step is the
program it was before, and the host draws are unchanged (the image steps come last there).

`rgb_noise='synthetic'` (VI-Net: rendered images only) needs a per-sample flag the batch does
not carry, so config/checks.py asks for `image_ops='host'` with it.
"""

from typing import NamedTuple

import dm_pix
import jax
import jax.numpy as jnp
import ml_collections

from sphere_jax.data import device_rgb_noise
from sphere_jax.data.types import Batch

IMAGE_OPS = ("device", "host")
# The step key's fold for the augmentation: the loss's and dropout's keys stay those of a run
# without it (train/step.py splits the step key into those two).
AUGMENT_FOLD = 3


def image_ops(cfg: ml_collections.ConfigDict) -> str:
  """Where the image steps run: `cfg.image_ops` ('host' for hand-built sections without it)."""
  return cfg.get("image_ops", "host")


def device_active(cfg: ml_collections.ConfigDict) -> bool:
  """Whether the train step augments images: device ops and a non-zero strength or noise."""
  where = image_ops(cfg)
  if where not in IMAGE_OPS:
    raise ValueError(f"augment.image_ops={where!r}: choose one of {', '.join(IMAGE_OPS)}")
  if where == "device" and cfg.rgb_noise == "synthetic":  # config/checks.py says so first
    raise ValueError("augment.rgb_noise='synthetic' needs augment.image_ops='host'")
  return where == "device" and (any(cfg.color_jitter) or cfg.rgb_noise == "all")


def augment_key(state_key: jax.Array, step) -> jax.Array:
  """The augmentation key of a step: fold_in(fold_in(key, step), AUGMENT_FOLD)."""
  return jax.random.fold_in(jax.random.fold_in(state_key, step), AUGMENT_FOLD)


class JitterDraw(NamedTuple):
  """One example's colour jitter draw (augment.ColorJitterParams, as arrays)."""

  order: jax.Array  # (4,) int32 permutation of 0 brightness, 1 contrast, 2 saturation, 3 hue
  factors: jax.Array  # (4,) float32 brightness, contrast, saturation factors; hue shift


def draw_color_jitter(key: jax.Array, strengths: tuple[float, ...]) -> JitterDraw:
  """torchvision's `ColorJitter.get_params` for (brightness, contrast, saturation, hue)."""
  k_order, k_factors = jax.random.split(key)
  b, c, s, h = (float(x) for x in strengths)
  low = jnp.array([max(0.0, 1.0 - b), max(0.0, 1.0 - c), max(0.0, 1.0 - s), -h], jnp.float32)
  high = jnp.array([1.0 + b, 1.0 + c, 1.0 + s, h], jnp.float32)
  u = jax.random.uniform(k_factors, (4,))
  return JitterDraw(jax.random.permutation(k_order, 4), low + (high - low) * u)


def _gray(x: jax.Array) -> jax.Array:
  return dm_pix.rgb_to_grayscale(x)  # torchvision's (and TF's) ITU-R 601-2 weights, (..., 1)


def apply_color_jitter(image, colors, params: JitterDraw, strengths: tuple[float, ...]):
  """One jitter draw on the crop and the point colours alike (`augment.apply_color_jitter`).

  Args:
    image: (S, S, 3) float32 RGB in [0, 1].
    colors: (N, 3) float32 RGB in [0, 1].
    params: from `draw_color_jitter`.
    strengths: the config's four strengths; a 0 leaves its step out (no factor applied).

  Returns:
    (image, colors), float32 in [0, 1].
  """
  clip = lambda x: jnp.clip(x, 0.0, 1.0)

  def brightness(x, _, f):
    return clip(x * f)

  def contrast(x, mean, f):
    return clip(f * x + (1.0 - f) * mean)

  def saturation(x, _, f):
    return clip(f * x + (1.0 - f) * _gray(x))

  def hue(x, _, f):
    return clip(dm_pix.adjust_hue(x, f))  # torchvision: h <- (h + f) mod 1

  steps = [brightness, contrast, saturation, hue]
  identity = lambda x, mean, f: x
  steps = [step if strengths[k] else identity for k, step in enumerate(steps)]

  def stage(k, image, colors):
    def branch(op):
      def run(image, colors):
        mean = jnp.mean(_gray(image))  # contrast's grey mean: the crop's, at this stage
        f = params.factors[op]
        return steps[op](image, mean, f), steps[op](colors, mean, f)

      return run

    return jax.lax.switch(params.order[k], [branch(op) for op in range(4)], image, colors)

  for k in range(4):
    image, colors = stage(k, image, colors)
  return image, colors


def augment_example(key, image, colors, pixel_index, strengths: tuple[float, ...], noise: bool):
  """Colour jitter, then the image noise, of one crop and its points (the host's order).

  Args:
    key: this example's key.
    image: (S, S, 3) uint8 RGB crop.
    colors: (N, 3) float32 RGB in [0, 1] of the points.
    pixel_index: (N,) int flat indices of the points' pixels in the crop.
    strengths: colour jitter (brightness, contrast, saturation, hue); all 0: no jitter.
    noise: apply `rgb_add_noise`.

  Returns:
    (image (S, S, 3) uint8, colors (N, 3) float32 in [0, 1]).
  """
  k_jitter, k_noise = jax.random.split(key)
  levels = image.astype(jnp.float32)
  colors = colors.astype(jnp.float32)
  if any(strengths):
    params = draw_color_jitter(k_jitter, strengths)
    jittered, colors = apply_color_jitter(levels / 255.0, colors, params, strengths)
    levels = jnp.clip(jnp.round(jittered * 255.0), 0.0, 255.0)  # the host rounds here too
  if noise:
    levels, colors = device_rgb_noise.rgb_add_noise(levels, colors, pixel_index, k_noise)
  return levels.astype(jnp.uint8), colors


def augment_batch(key: jax.Array, batch: Batch, cfg: ml_collections.ConfigDict) -> Batch:
  """The image steps of `cfg` (the `config.augment` section) on a batch; the batch if none.

  Example i uses fold_in(key, i), so its draw does not depend on the batch size or the mesh.
  """
  if not device_active(cfg):
    return batch
  strengths = tuple(float(x) for x in cfg.color_jitter)
  noise = cfg.rgb_noise == "all"
  keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(batch.image.shape[0]))
  example = lambda k, im, c, p: augment_example(k, im, c, p, strengths, noise)
  image, rgb = jax.vmap(example)(keys, batch.image, batch.rgb, batch.pixel_index)
  return batch._replace(image=image, rgb=rgb)
