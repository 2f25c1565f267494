"""Checks a DINOv2 weight file through the project's reader: `sphere-jax dinov2_check`.

  python -m sphere_jax.cli.dinov2_check --checkpoint weights/dinov2_vits14_pretrain.pth
  python -m sphere_jax.cli.dinov2_check --checkpoint model.safetensors --reference tokens.npy

What it computes and compares: sphere_jax/models/dinov2_check.py.
"""

import os
import sys

from absl import flags

from sphere_jax import command_line

USAGE = """\
Loads a DINOv2 checkpoint through the project's reader, prints the token checksum of a fixed input.
usage: python -m sphere_jax.cli.dinov2_check --checkpoint FILE [--reference tokens.npy]"""


def define_flags(fv: flags.FlagValues, argv) -> None:
  del argv
  flags.DEFINE_string(
    "checkpoint", None, "dinov2_vits14_pretrain.pth or model.safetensors.", flag_values=fv
  )
  flags.DEFINE_string(
    "reference",
    None,
    "tokens.npy from the official torch model for the same input.",
    flag_values=fv,
  )
  flags.DEFINE_string(
    "image",
    None,
    "Input .npy (H, W, 3) uint8 or image file (default: the fixed pattern).",
    flag_values=fv,
  )
  flags.DEFINE_integer("size", 224, "Side of the fixed pattern (a multiple of 14).", flag_values=fv)
  flags.DEFINE_integer("num_heads", None, "Attention heads (default: width / 64).", flag_values=fv)
  flags.DEFINE_float(
    "tolerance", 1e-3, "Largest relative difference from --reference that passes.", flag_values=fv
  )


def check_from_flags(fv: flags.FlagValues) -> int:
  if not fv.checkpoint:
    raise ValueError("--checkpoint FILE is required (see --help)")
  if not os.path.isfile(fv.checkpoint):
    raise FileNotFoundError(f"--checkpoint {fv.checkpoint}: no such file")
  import numpy as np

  from sphere_jax.models import dinov2_check

  image = dinov2_check.read_image(fv.image) if fv.image else dinov2_check.pattern_image(fv.size)
  tokens = dinov2_check.patch_tokens(fv.checkpoint, image, fv.num_heads)
  flat = tokens.astype(np.float64)
  print(f"loaded {fv.checkpoint} through sphere_jax.models.dinov2_weights")
  print(f"input {image.shape} uint8 {'from ' + fv.image if fv.image else 'pattern_image()'}")
  print(
    f"tokens {tokens.shape} {tokens.dtype}: checksum sum {flat.sum():.6g}, "
    f"sum |x| {np.abs(flat).sum():.6g}, token[0, 0, 0, :4] {np.round(tokens[0, 0, 0, :4], 5)}"
  )
  if not fv.reference:
    return 0
  reference = np.load(fv.reference, allow_pickle=False)
  error = dinov2_check.compare(tokens, reference)
  verdict = "OK" if error <= fv.tolerance else "MISMATCH"
  print(
    f"{verdict}: max |ours - reference| / max |reference| = {error:.3g} "
    f"(tolerance {fv.tolerance:g}) against {fv.reference}"
  )
  return 0 if verdict == "OK" else 1


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None: exits with the status) or these flags from Python."""
  return command_line.run(USAGE, define_flags, check_from_flags, argv)


if __name__ == "__main__":
  sys.exit(main())
