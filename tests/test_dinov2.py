"""Tests for sphere_jax.models.dinov2 against the official DINOv2 code.

The oracle is tests/fixtures/dinov2/reference.npz, written by the official `DinoVisionTransformer`
(PyPI `dinov2`, torch CPU) for a reduced model (518 px / 37x37 position grid, width 32, depth 2,
randomised LayerScale, norms and biases): `forward_features(x)['x_prenorm'][:, 1:]` of a 224 px
image and the model's own interpolated position embeddings. Set SPHERE_DINOV2_FULL_FIXTURE to the
directory of `make_dinov2_fixture.py --full DIR` to also check the full-size ViT-S/14.
"""

import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from sphere_jax.models import dinov2, dinov2_weights

FIXTURES = pathlib.Path(__file__).parent / "fixtures" / "dinov2"
TINY = dict(embed_dim=32, depth=2, num_heads=2)
MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])


def _rel_err(got, want) -> float:
  return float(np.abs(np.asarray(got, np.float64) - want).max() / np.abs(want).max())


def _normalise(image_uint8):
  return ((image_uint8 / 255.0 - MEAN) / STD).astype(np.float32)  # float64 oracle, cast


@pytest.fixture(scope="module")
def reference():
  return dict(np.load(FIXTURES / "reference.npz"))


@pytest.fixture(scope="module")
def forward():
  """One jitted forward for the tiny model; weights are an argument, so it compiles once."""
  model = nnx.eval_shape(lambda: dinov2.DinoV2(**TINY, rngs=nnx.Rngs(0)))  # loaded below
  graphdef, _ = nnx.split(model)

  @jax.jit
  def apply(state, images):
    return nnx.merge(graphdef, state)(images)

  def run(checkpoint, images):
    dinov2.load_pretrained(model, checkpoint)
    return np.asarray(apply(nnx.state(model), images))

  return run


def test_vits14_has_22_056_576_parameters():
  model = nnx.eval_shape(lambda: dinov2.DinoV2(rngs=nnx.Rngs(0)))
  params = nnx.state(model, nnx.Param)
  assert sum(x.size for x in jax.tree.leaves(params)) == 22_056_576
  assert params["pos_embed"].shape == (1, 1 + 37 * 37, 384)
  assert params["norm"]["scale"].shape == (384,)  # present though x_prenorm skips it


@pytest.mark.parametrize("checkpoint", ["vit_tiny.pth", "vit_tiny.safetensors"])
def test_patch_tokens_match_official_x_prenorm(forward, reference, checkpoint):
  image = reference["image"]  # (1, 224, 224, 3) uint8
  # A second, different image in the batch: row 0 must not depend on it.
  batch = np.concatenate([_normalise(image), _normalise(image[:, ::-1])])
  tokens = forward(FIXTURES / checkpoint, batch)
  assert tokens.shape == (2, 16, 16, 32)
  assert _rel_err(tokens[:1], reference["tokens"]) < 1e-4
  # And the tokens are not trivially the same for both images.
  assert _rel_err(tokens[1:], reference["tokens"]) > 1e-2


def test_position_embedding_interpolation_matches_official(reference):
  model = nnx.eval_shape(lambda: dinov2.DinoV2(**TINY, rngs=nnx.Rngs(0)))
  dinov2.load_pretrained(model, FIXTURES / "vit_tiny.pth")
  want = reference["pos_embed_16"]  # torch F.interpolate bicubic, scale_factor 16.1 / 37
  assert _rel_err(model.interpolated_pos_embed(16, 16), want) < 1e-5
  # The same resampling in float64 NumPy with the two matrices.
  grid = np.asarray(model.pos_embed[...][0, 1:], np.float64).reshape(37, 37, -1)
  w = dinov2.bicubic_matrix(37, 16.1 / 37)
  assert _rel_err(np.einsum("ij,kl,jld->ikd", w, w, grid), want) < 1e-5
  # The learned grid is used as is, without resampling, as the official code does at 518 px.
  np.testing.assert_array_equal(model.interpolated_pos_embed(37, 37), grid.astype(np.float32))


def test_bicubic_matrix_laws():
  w = dinov2.bicubic_matrix(37, 16.1 / 37)
  assert w.shape == (16, 37)
  np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)  # partition of unity
  np.testing.assert_allclose(dinov2.bicubic_matrix(9, 1.0), np.eye(9), atol=1e-12)
  # Keys' cubic convolution with A = -0.75 (aten's get_cubic_upsample_coefficients), worked by
  # hand: upsampling x2, output 4 samples x = 1.75 (taps 0..3, t = 0.75); output 0 samples
  # x = -0.25, whose taps -2, -1, 0 clamp onto the border sample.
  up = dinov2.bicubic_matrix(10, 2.0)
  np.testing.assert_allclose(up[4, :4], [-0.03515625, 0.26171875, 0.87890625, -0.10546875])
  np.testing.assert_allclose(up[0, :2], [1.10546875, -0.10546875])
  assert not up[4, 4:].any() and not up[0, 2:].any()
  # The scale factor, not in/out, maps coordinates: the +0.1 offset shifts the samples.
  assert not np.allclose(w, dinov2.bicubic_matrix(37, 16 / 37)[:16])


def test_output_is_frozen():
  model = nnx.eval_shape(lambda: dinov2.DinoV2(**TINY, rngs=nnx.Rngs(0)))
  dinov2.load_pretrained(model, FIXTURES / "vit_tiny.pth")
  graphdef, state = nnx.split(model)
  images = jnp.asarray(np.random.default_rng(0).normal(size=(1, 28, 28, 3)), jnp.float32)
  loss = jax.jit(jax.value_and_grad(lambda s: jnp.sum(nnx.merge(graphdef, s)(images) ** 2)))
  value, grads = loss(state)
  assert value > 0
  leaves = jax.tree.leaves(grads)
  assert len(leaves) == 7 + 2 * 14 and all(not np.any(np.asarray(g)) for g in leaves)


def test_bad_images_are_refused():
  model = nnx.eval_shape(lambda: dinov2.DinoV2(**TINY, rngs=nnx.Rngs(0)))
  with pytest.raises(ValueError, match="normalize_image"):
    model(jnp.zeros((1, 28, 28, 3), jnp.uint8))
  with pytest.raises(ValueError, match="not a multiple of the patch size 14"):
    model(jnp.zeros((1, 30, 28, 3)))
  with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
    model(jnp.zeros((28, 28, 3)))


@pytest.mark.parametrize(
  "shape, message",
  [
    (dict(TINY, depth=3), r"missing 'blocks\.2\.norm1\.weight'"),
    (dict(TINY, depth=1), r"unexpected 'blocks\.1\.attn\.qkv\.weight'"),
    (dict(TINY, embed_dim=48, num_heads=3), r"mis-shaped 'blocks\.0\.attn\.qkv\.weight'"),
    (dict(TINY, pos_grid=16), r"mis-shaped 'pos_embed'.*\(1, 1370, 32\)"),
  ],
)
def test_checkpoint_that_does_not_fit_the_model_is_refused(shape, message):
  model = nnx.eval_shape(lambda: dinov2.DinoV2(**shape, rngs=nnx.Rngs(0)))
  with pytest.raises(dinov2_weights.CheckpointError, match=message) as err:
    dinov2.load_pretrained(model, FIXTURES / "vit_tiny.safetensors")
  assert "vit_tiny.safetensors" in str(err.value)


FULL = os.environ.get("SPHERE_DINOV2_FULL_FIXTURE", "")


@pytest.mark.skipif(not FULL, reason="set SPHERE_DINOV2_FULL_FIXTURE (make_dinov2_fixture --full)")
@pytest.mark.parametrize(
  "checkpoint", ["dinov2_vits14_random.pth", "dinov2_vits14_random.safetensors"]
)
def test_full_vits14_matches_official(checkpoint):
  ref = np.load(pathlib.Path(FULL) / "reference.npz")
  model = nnx.eval_shape(lambda: dinov2.DinoV2(rngs=nnx.Rngs(0)))
  dinov2.load_pretrained(model, pathlib.Path(FULL) / checkpoint)
  graphdef, state = nnx.split(model)
  tokens = jax.jit(lambda s, x: nnx.merge(graphdef, s)(x))(state, _normalise(ref["image"]))
  pos_err = _rel_err(model.interpolated_pos_embed(16, 16), ref["pos_embed_16"])
  err = _rel_err(tokens, ref["tokens"])
  print(f"\n{checkpoint}: tokens max rel err {err:.2e}, pos embed {pos_err:.2e}")
  assert err < 1e-4 and pos_err < 1e-5


def test_scanned_blocks_equal_the_python_loop(reference):
  """scan=True (one compiled block) and scan=False (the default loop) give the same tokens."""
  batch = _normalise(reference["image"])
  out = []
  for scan in (True, False):
    model = nnx.eval_shape(lambda s=scan: dinov2.DinoV2(**TINY, scan=s, rngs=nnx.Rngs(0)))
    dinov2.load_pretrained(model, FIXTURES / "vit_tiny.pth")
    out.append(np.asarray(model(batch)))
  np.testing.assert_allclose(out[0], out[1], rtol=1e-5, atol=1e-5)
  assert _rel_err(out[0], reference["tokens"]) < 1e-4
