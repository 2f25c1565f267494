"""Checks a DINOv2 weight file through the project's reader: token checksum, and a comparison.

  python -m sphere_jax.cli.dinov2_check --checkpoint weights/dinov2_vits14_pretrain.pth
  python -m sphere_jax.cli.dinov2_check --checkpoint model.safetensors --reference tokens.npy

The file (torch-hub `.pth` or Hugging Face `model.safetensors`) is read by the same code
training uses (`dinov2.load_pretrained`); the model's shape is read off the weights. The input
is a fixed 224 x 224 RGB pattern, `pattern_image()`, that a few lines of NumPy rebuild next to
the official torch model (the snippet is in docs/data.md), so `--reference tokens.npy` compares
our patch tokens with the official `forward_features(x)["x_prenorm"][:, 1:]` of the same
weights and input. It prints the tokens' shape and checksum, and with a reference the largest
difference relative to the reference's largest magnitude: exit status 0 within `--tolerance`,
1 beyond it.
"""

import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # torchvision's Normalize, as image_features uses
IMAGENET_STD = (0.229, 0.224, 0.225)
HEAD_DIM = 64  # every DINOv2 ViT (S/14: 384 = 6 x 64, B: 12 x 64, L: 16 x 64)


def pattern_image(size: int = 224) -> np.ndarray:
  """(size, size, 3) uint8: pixel (y, x, c) = (3 y + 5 x + 71 c) mod 256, a sawtooth per channel."""
  y, x, c = np.meshgrid(np.arange(size), np.arange(size), np.arange(3), indexing="ij")
  return ((3 * y + 5 * x + 71 * c) % 256).astype(np.uint8)


def read_image(path: str) -> np.ndarray:
  """(H, W, 3) uint8 RGB from a .npy ((H, W, 3) or (1, H, W, 3) uint8) or an image file."""
  if path.endswith(".npy"):
    image = np.load(path, allow_pickle=False)  # arrays only: never code from a data file
  else:
    import cv2

    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
      raise FileNotFoundError(f"--image {path}: not a readable image file")
    image = bgr[..., ::-1]
  if image.ndim == 4 and image.shape[0] == 1:
    image = image[0]
  if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
    raise ValueError(f"--image {path}: want (H, W, 3) uint8 RGB, got {image.dtype} {image.shape}")
  return np.ascontiguousarray(image)


def model_shape(weights: dict, num_heads: int | None = None) -> dict:
  """DinoV2 constructor arguments read off imported weights (our layout)."""
  patch, _, _, dim = weights[("patch_embed", "kernel")].shape
  depth = 1 + max(p[1] for p in weights if p[0] == "blocks")
  hidden = weights[("blocks", 0, "mlp", "fc1", "kernel")].shape[1]
  grid = int(round(np.sqrt(weights[("pos_embed",)].shape[1] - 1)))
  if num_heads is None:
    if dim % HEAD_DIM:
      raise ValueError(f"width {dim} is not a multiple of {HEAD_DIM}: pass --num_heads")
    num_heads = dim // HEAD_DIM
  return dict(
    embed_dim=dim,
    depth=depth,
    num_heads=num_heads,
    patch_size=patch,
    mlp_ratio=hidden / dim,
    pos_grid=grid,
  )


def patch_tokens(checkpoint: str, image: np.ndarray, num_heads: int | None = None) -> np.ndarray:
  """(1, H / p, W / p, D) float32 `x_prenorm` patch tokens of `image` under `checkpoint`."""
  import jax
  import jax.numpy as jnp
  from flax import nnx

  from sphere_jax.models import dinov2, dinov2_weights

  shape = model_shape(dinov2_weights.load_dinov2_weights(checkpoint), num_heads)
  model = nnx.eval_shape(lambda: dinov2.DinoV2(**shape, rngs=nnx.Rngs(0)))
  dinov2.load_pretrained(model, checkpoint)  # every parameter replaced, shapes checked
  x = (image[None] / 255.0 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
  # Full float32 matmuls: a GPU's default (TF32) would differ from torch's CPU float32 by more
  # than the tolerance over 12 blocks, and this is a check of the weights, not of speed.
  with jax.default_matmul_precision("highest"):
    return np.asarray(model(jnp.asarray(x, jnp.float32)))


def compare(tokens: np.ndarray, reference: np.ndarray) -> float:
  """max |tokens - reference| / max |reference|, after matching (1, N, D) to (1, h, w, D)."""
  ref = np.asarray(reference, np.float64)
  ours = np.asarray(tokens, np.float64)
  if ref.size != ours.size:
    raise ValueError(
      f"reference has shape {ref.shape}, our tokens {ours.shape} ({ours.shape[-1]} channels "
      f"per token): was it computed for the same input, x_prenorm[:, 1:] without the CLS token?"
    )
  ref = ref.reshape(ours.shape)
  return float(np.abs(ours - ref).max() / np.abs(ref).max())


if __name__ == "__main__":  # the tool moved to sphere_jax/cli/ (docs/architecture.md#command-lines)
  raise SystemExit("error: this module is the library of `python -m sphere_jax.cli.dinov2_check`"
                   " (or `sphere-jax dinov2_check`): run that")
