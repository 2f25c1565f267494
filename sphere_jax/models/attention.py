"""Attention as pure per-example functions: q, k, v (T, H, D) -> (T, H, D).

Three interchangeable kernels, picked by `config.model.attention`:

- `softmax`: exact attention, two einsums and a softmax (XLA); `attention_implementation=
  'cudnn'` hands it to `jax.nn.dot_product_attention` (cuDNN flash attention on GPU). Its
  (H, T, T) logits make memory quadratic in the number of cells T.
- `chunked`: the same exact softmax attention, evaluated one block of queries at a time under
  `lax.map` (Rabe & Staats 2021, "Self-attention does not need O(n^2) memory"), so the live
  logits are (H, chunk, T): memory grows linearly in T for a fixed chunk. Gradients are
  rematerialised per chunk (`jax.checkpoint`) so the backward pass keeps the same bound.
- `linear`: kernelised linear attention (Katharopoulos et al. 2020, phi(x) = elu(x) + 1), the
  paper's suggested remedy for attention's quadratic cost (its Limitations): O(T) time and memory.

Callers `jax.vmap` these over the batch.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp

AttentionFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

NAMES = ("softmax", "chunked", "linear")  # the values of config.model.attention


def softmax_attention(
  q: jax.Array, k: jax.Array, v: jax.Array, *, implementation: str | None = None
) -> jax.Array:
  """Exact scaled dot-product attention. q, k, v: (T, H, D) -> (T, H, D).

  With no `implementation` the two einsums and a softmax are written out: the same values and
  gradients as `jax.nn.dot_product_attention`'s XLA path (bitwise, on CPU at (192, 4, 16)),
  without its grouped-query reshapes and mask broadcasts over the (H, T, T) logits, which
  cost 10% of an attention forward and backward on CPU. A named implementation ('cudnn',
  'xla') goes to `jax.nn.dot_product_attention`.
  """
  if implementation:
    return jax.nn.dot_product_attention(q, k, v, implementation=implementation)
  # Scale q, (T, H, D), rather than the (H, T, T) logits.
  logits = jnp.einsum("thd,shd->hts", q * q.shape[-1] ** -0.5, k)
  return jnp.einsum("hts,shd->thd", jax.nn.softmax(logits, axis=-1), v)


def chunked_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, chunk: int = 512) -> jax.Array:
  """Exact softmax attention with memory linear in T: queries are processed `chunk` at a time.

  q, k, v: (T, H, D) -> (T, H, D). `chunk` bounds the block size; the blocks are balanced
  (ceil(T / chunk) blocks of equal size), so a HEALPix T = 12 nside^2 such as 768 runs as 2 blocks
  of 384 rather than 512 + 256 padded to 2 x 512. What padding remains sits on the query side
  only (no key is masked) and its rows are dropped.
  """
  if chunk < 1:
    raise ValueError(
      f"chunked_attention: chunk={chunk} must be >= 1 (config.model.attention_chunk)"
    )
  t = q.shape[0]
  num_chunks = -(-t // min(chunk, t))
  chunk = -(-t // num_chunks)
  pad = num_chunks * chunk - t
  q_blocks = jnp.pad(q, ((0, pad), (0, 0), (0, 0))).reshape(num_chunks, chunk, *q.shape[1:])

  @jax.checkpoint
  def one_block(q_block):
    return softmax_attention(q_block, k, v)

  out = jax.lax.map(one_block, q_blocks)
  return out.reshape(num_chunks * chunk, *q.shape[1:])[:t]


def linear_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, eps: float = 1e-6) -> jax.Array:
  """Linear attention with the elu + 1 feature map. q, k, v: (T, H, D) -> (T, H, D).

  softmax(q k^T) v is replaced by phi(q) (phi(k)^T v) / (phi(q) sum_t phi(k_t)); phi > 0 keeps the
  normaliser positive, and `eps` keeps it away from 0 for gradient safety.
  """
  phi_q = jax.nn.elu(q) + 1.0
  phi_k = jax.nn.elu(k) + 1.0
  kv = jnp.einsum("thd,the->hde", phi_k, v)  # (H, D, D)
  normaliser = jnp.einsum("thd,hd->th", phi_q, phi_k.sum(axis=0))  # (T, H)
  return jnp.einsum("thd,hde->the", phi_q, kv) / (normaliser[..., None] + eps)


def get(name: str, *, chunk: int = 512, implementation: str = "") -> AttentionFn:
  """The per-example attention function for a config name."""
  if name == "softmax":
    impl = implementation or None
    return lambda q, k, v: softmax_attention(q, k, v, implementation=impl)
  if name == "chunked":
    return lambda q, k, v: chunked_attention(q, k, v, chunk=chunk)
  if name == "linear":
    return linear_attention
  raise ValueError(f"config.model.attention={name!r}: choose one of softmax, chunked, linear")
