"""Tests for sphere_jax.models.resnet (the trainable ResNet18 ablation backbone)."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from sphere_jax.models import resnet

# torchvision resnet18: 11,689,512 parameters, minus the 512 x 1000 + 1000 classifier.
TORCHVISION_RESNET18_TRUNK = 11_689_512 - 513_000


def test_parameter_count_is_torchvisions_trunk():
  model = nnx.eval_shape(lambda: resnet.ResNet18(rngs=nnx.Rngs(0)))
  params = nnx.state(model, nnx.Param)
  assert sum(x.size for x in jax.tree.leaves(params)) == TORCHVISION_RESNET18_TRUNK
  # BatchNorm running statistics are state, not parameters.
  assert len(jax.tree.leaves(nnx.state(model, nnx.BatchStat))) == 2 * 20


def test_output_stride_16():
  model = nnx.eval_shape(lambda: resnet.ResNet18(rngs=nnx.Rngs(0)))
  for size, grid in ((224, 14), (64, 4), (65, 5)):
    out = jax.eval_shape(lambda m, x: m(x), model, jnp.zeros((1, size, size, 3)))
    assert out.shape == (1, grid, grid, resnet.OUT_CHANNELS)


def test_batchnorm_modes_and_gradients():
  # Weights from NumPy: JAX's threefry init of 11M parameters is slow on a small CPU.
  graphdef, params, rest = nnx.split(
    nnx.eval_shape(lambda: resnet.ResNet18(rngs=nnx.Rngs(0))), nnx.Param, ...
  )
  rng = np.random.default_rng(1)
  params = jax.tree.map(
    lambda x: (
      jnp.asarray(rng.normal(size=x.shape) * (2.0 / np.prod(x.shape[:-1])) ** 0.5)
      if len(x.shape) == 4
      else jnp.ones(x.shape) + 0.1 * rng.normal(size=x.shape)
    ),
    params,
  )
  rest = jax.tree_util.tree_map_with_path(  # running statistics: mean 0, var 1
    lambda path, x: jnp.full(x.shape, float(path[-2].key == "var"), x.dtype), rest
  )
  model = nnx.merge(graphdef, params, rest)
  images = jnp.asarray(np.random.default_rng(0).normal(size=(2, 32, 32, 3)), jnp.float32)

  @nnx.jit
  def grads_in_training_mode(m):
    return nnx.grad(lambda m: jnp.mean(m(images) ** 2))(m)

  assert not np.any(np.asarray(model.bn1.mean[...]))
  grads = grads_in_training_mode(model)
  # Trainable end to end: the stem receives gradient.
  assert np.any(np.asarray(grads["conv1"]["kernel"]))
  # Training mode normalises with batch statistics and updates the running averages.
  assert np.any(np.asarray(model.bn1.mean[...]))
  # Evaluation mode uses the running averages: each example is independent of the batch.
  model.eval()
  forward = nnx.jit(lambda m, x: m(x))
  other = forward(model, jnp.concatenate([images[:1], -images[1:]]))
  np.testing.assert_allclose(forward(model, images)[:1], other[:1], rtol=1e-5, atol=1e-5)
