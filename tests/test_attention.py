"""Tests of sphere_jax.models.attention against NumPy float64 oracles.

Oracles are written here from the formulas (softmax(q k^T / sqrt(D)) v; Katharopoulos et al.'s
phi(q) (phi(k)^T v) / (phi(q) sum phi(k)) with phi = elu + 1), never from the code under test.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphere_jax.models import attention

T, H, D = 300, 2, 8  # T = 300 is not a multiple of the chunk: exercises the padded block
CHUNK = 128


def _qkv(seed: int, t: int = T, dtype=np.float32):
  rng = np.random.default_rng(seed)
  return tuple(rng.normal(size=(t, H, D)).astype(dtype) for _ in range(3))


def softmax_oracle(q, k, v):
  """Exact attention in float64 NumPy, head by head."""
  q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
  out = np.empty_like(q)
  for h in range(q.shape[1]):
    logits = q[:, h] @ k[:, h].T / np.sqrt(q.shape[-1])
    w = np.exp(logits - logits.max(axis=1, keepdims=True))
    out[:, h] = (w / w.sum(axis=1, keepdims=True)) @ v[:, h]
  return out


def linear_oracle(q, k, v, eps=1e-6):
  """Linear attention in float64 NumPy, one query at a time."""
  phi = lambda x: np.where(x > 0, x + 1.0, np.exp(np.minimum(x, 0.0)))  # elu(x) + 1
  q, k, v = (np.asarray(x, np.float64) for x in (q, k, v))
  out = np.empty_like(q)
  for h in range(q.shape[1]):
    pk = phi(k[:, h])  # (T, D)
    kv = pk.T @ v[:, h]  # (D, D)
    z = pk.sum(axis=0)  # (D,)
    for t in range(q.shape[0]):
      pq = phi(q[t, h])
      out[t, h] = pq @ kv / (pq @ z + eps)
  return out


def _reference_loss(q, k, v):
  """sum(attention(q, k, v) * W) with a fixed W, written in plain jnp (float64 oracle)."""
  logits = jnp.einsum("thd,shd->hts", q, k) / jnp.sqrt(q.shape[-1])
  out = jnp.einsum("hts,shd->thd", jax.nn.softmax(logits, axis=-1), v)
  return jnp.sum(out * _weights(out.shape, out.dtype))


def _weights(shape, dtype):
  return jnp.asarray(np.random.default_rng(99).normal(size=shape), dtype)


softmax_fn = jax.jit(attention.get("softmax"))
chunked_fn = jax.jit(attention.get("chunked", chunk=CHUNK))
linear_fn = jax.jit(attention.get("linear"))


def test_softmax_and_chunked_match_float64_oracle():
  q, k, v = _qkv(0)
  want = softmax_oracle(q, k, v)
  np.testing.assert_allclose(softmax_fn(q, k, v), want, atol=2e-6)
  np.testing.assert_allclose(chunked_fn(q, k, v), want, atol=2e-6)


def test_chunked_equals_softmax_including_gradients():
  q, k, v = _qkv(1)
  np.testing.assert_allclose(chunked_fn(q, k, v), softmax_fn(q, k, v), atol=1e-6)

  def loss(fn):
    return lambda q, k, v: jnp.sum(fn(q, k, v) * _weights(q.shape, q.dtype))

  g_chunked = jax.jit(jax.grad(loss(attention.get("chunked", chunk=CHUNK)), (0, 1, 2)))(q, k, v)
  g_softmax = jax.jit(jax.grad(loss(attention.get("softmax")), (0, 1, 2)))(q, k, v)
  for a, b in zip(g_chunked, g_softmax):
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_chunked_gradients_match_float64_oracle():
  # jax.nn.dot_product_attention accumulates its logits in float32 even for float64 inputs,
  # so the kernel runs in float32 and the oracle (plain jnp softmax) in float64.
  qkv = _qkv(2, t=70)
  fn = attention.get("chunked", chunk=32)  # 3 balanced blocks of 24, 2 padding rows
  loss = lambda q, k, v: jnp.sum(fn(q, k, v) * _weights(q.shape, q.dtype))
  got = jax.jit(jax.grad(loss, (0, 1, 2)))(*qkv)
  with jax.enable_x64(True):
    want = jax.grad(_reference_loss, (0, 1, 2))(*(jnp.asarray(x, jnp.float64) for x in qkv))
    want = [np.asarray(w) for w in want]
  for a, b in zip(got, want):
    np.testing.assert_allclose(a, b, atol=2e-6)


def test_linear_attention_matches_float64_oracle():
  q, k, v = _qkv(3)
  np.testing.assert_allclose(linear_fn(q, k, v), linear_oracle(q, k, v), rtol=2e-5, atol=2e-6)


def test_linear_attention_gradients_are_finite_for_large_negative_logits():
  # elu(x) + 1 -> 0 for x -> -inf: the eps keeps the normaliser (and the gradient) finite.
  q, k, v = (jnp.full((4, 1, 2), -80.0),) * 2 + (jnp.ones((4, 1, 2)),)
  g = jax.grad(lambda q: jnp.sum(attention.linear_attention(q, k, v)))(q)
  assert np.all(np.isfinite(g))


def test_batched_call_equals_per_example_vmap():
  # The encoder vmaps the per-example function; a (B, T, H, D) call must agree with it.
  q, k, v = (np.stack([a, b]) for a, b in zip(_qkv(4), _qkv(5)))
  for fn in (softmax_fn, chunked_fn, linear_fn):
    want = np.stack([fn(q[i], k[i], v[i]) for i in range(2)])
    np.testing.assert_allclose(jax.vmap(fn)(q, k, v), want, atol=1e-6)


def _grad_temp_bytes(name: str, t: int) -> int:
  """Compiled temporary memory of d/d(q,k,v) sum(attention^2) at T = t (H = 4, D = 32)."""
  fn = attention.get(name, chunk=256)
  spec = jax.ShapeDtypeStruct((t, 4, 32), jnp.float32)
  loss = lambda q, k, v: jnp.sum(fn(q, k, v) ** 2)
  compiled = jax.jit(jax.grad(loss, (0, 1, 2))).lower(spec, spec, spec).compile()
  return compiled.memory_analysis().temp_size_in_bytes


def test_memory_growth_chunked_linear_softmax_quadratic():
  # 768 -> 3072 cells (HEALPix nside 8 -> 16): 4x the tokens.
  ratio = {n: _grad_temp_bytes(n, 3072) / _grad_temp_bytes(n, 768) for n in attention.NAMES}
  assert ratio["chunked"] <= 4.4, ratio
  assert ratio["linear"] <= 4.4, ratio
  assert ratio["softmax"] >= 7.0, ratio  # (H, T, T) logits dominate: towards 16x


def test_unknown_name_and_bad_chunk_raise():
  with pytest.raises(ValueError, match="softmax, chunked, linear"):
    attention.get("flash")
  with pytest.raises(ValueError, match="attention_chunk"):
    attention.chunked_attention(*_qkv(0, t=8), chunk=0)


def test_softmax_matches_jax_dot_product_attention():
  """The einsum kernel against jax.nn's implementation: values and gradients, float32."""
  q, k, v = (jnp.asarray(x) for x in _qkv(4, t=96))
  w = _weights(q.shape, q.dtype)
  ours = lambda q, k, v: jnp.sum(jnp.sin(attention.softmax_attention(q, k, v)) * w)
  theirs = lambda q, k, v: jnp.sum(jnp.sin(jax.nn.dot_product_attention(q, k, v)) * w)
  np.testing.assert_allclose(
    attention.softmax_attention(q, k, v), jax.nn.dot_product_attention(q, k, v), atol=1e-6
  )
  for a, b in zip(jax.grad(ours, (0, 1, 2))(q, k, v), jax.grad(theirs, (0, 1, 2))(q, k, v)):
    np.testing.assert_allclose(a, b, atol=1e-6)
  via = attention.get("softmax", implementation="xla")(q, k, v)
  np.testing.assert_array_equal(via, jax.nn.dot_product_attention(q, k, v, implementation="xla"))
