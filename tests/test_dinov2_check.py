"""Tests of `python -m sphere_jax.cli.dinov2_check` on the official-code fixtures.

tests/fixtures/dinov2/reference.npz holds the patch tokens the official torch DINOv2 computed
for its image with the random weights of vit_tiny.pth / vit_tiny.safetensors
(tests/fixtures/make_dinov2_fixture.py): the check must pass on them, through both files, and
fail on a reference 1% off.
"""

import pathlib

import numpy as np
import pytest

from sphere_jax.cli import dinov2_check as dinov2_check_cli
from sphere_jax.models import dinov2_check, dinov2_weights

FIXTURES = pathlib.Path(__file__).parent / "fixtures" / "dinov2"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
  ref = np.load(FIXTURES / "reference.npz")
  folder = tmp_path_factory.mktemp("dinov2_check")
  np.save(folder / "image.npy", ref["image"])
  d = ref["tokens"].shape[-1]
  # As the torch snippet saves it: x_prenorm[:, 1:], (1, N, D).
  np.save(folder / "tokens.npy", ref["tokens"].reshape(1, -1, d))
  np.save(folder / "tokens_off.npy", ref["tokens"] * 1.01)
  return folder


def _run(capsys, *args):
  status = dinov2_check_cli.main(list(args))
  return status, capsys.readouterr().out


@pytest.mark.parametrize("checkpoint", ["vit_tiny.pth", "vit_tiny.safetensors"])
def test_the_check_passes_on_the_official_tokens(capsys, inputs, checkpoint):
  status, out = _run(
    capsys,
    f"--checkpoint={FIXTURES / checkpoint}",
    f"--image={inputs / 'image.npy'}",
    f"--reference={inputs / 'tokens.npy'}",
    "--num_heads=2",
  )
  assert status == 0, out
  assert "tokens (1, 16, 16, 32) float32: checksum" in out
  assert "OK: max |ours - reference|" in out


def test_the_check_fails_on_a_perturbed_reference(capsys, inputs):
  status, out = _run(
    capsys,
    f"--checkpoint={FIXTURES / 'vit_tiny.pth'}",
    f"--image={inputs / 'image.npy'}",
    f"--reference={inputs / 'tokens_off.npy'}",
    "--num_heads=2",
  )
  assert status == 1
  assert "MISMATCH" in out and "0.0099" in out  # 1% of the largest token, relative


def test_model_shape_is_read_off_the_weights():
  weights = dinov2_weights.load_dinov2_weights(FIXTURES / "vit_tiny.pth")
  shape = dinov2_check.model_shape(weights, num_heads=2)
  assert shape == dict(
    embed_dim=32, depth=2, num_heads=2, patch_size=14, mlp_ratio=4.0, pos_grid=37
  )
  with pytest.raises(ValueError, match="width 32 is not a multiple of 64: pass --num_heads"):
    dinov2_check.model_shape(weights)


def test_the_fixed_pattern_is_the_documented_formula():
  image = dinov2_check.pattern_image()
  assert image.shape == (224, 224, 3) and image.dtype == np.uint8
  # (3 y + 5 x + 71 c) mod 256, worked by hand.
  assert image[0, 0].tolist() == [0, 71, 142]
  assert image[1, 2, 0] == 13 and image[100, 50, 1] == 621 % 256 == 109
  assert image[223, 223, 2] == (3 * 223 + 5 * 223 + 142) % 256


def test_bad_inputs_are_named(tmp_path, inputs):
  with pytest.raises(ValueError, match=r"reference has shape \(1, 10\), our tokens"):
    dinov2_check.compare(np.zeros((1, 16, 16, 32)), np.ones((1, 10)))
  np.save(tmp_path / "float.npy", np.zeros((8, 8, 3), np.float32))
  with pytest.raises(ValueError, match="float.npy: want \\(H, W, 3\\) uint8 RGB"):
    dinov2_check.read_image(str(tmp_path / "float.npy"))
  with pytest.raises(FileNotFoundError, match="no such file"):
    dinov2_check_cli.main([f"--checkpoint={tmp_path / 'missing.pth'}"])


def test_help_is_short_and_every_flag_says_what_it_is(capsys):
  assert dinov2_check_cli.main(["--help"]) == 0
  lines = capsys.readouterr().out.splitlines()
  assert len(lines) <= 25 and lines[1].startswith("usage: python -m sphere_jax.cli.dinov2_check")
  flag_lines = [line for line in lines if line.startswith("  --")]
  names = {line.split()[0].split("=")[0] for line in flag_lines}
  assert names == {"--checkpoint", "--reference", "--image", "--size", "--num_heads", "--tolerance"}
  assert all(len(line.split()) > 1 for line in flag_lines)  # a help text beside each
