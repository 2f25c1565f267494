"""The optimizer and schedule of sphere_jax/train/state.py, by hand computation.

The paper's appendix gives Adam, lr 1e-3, cosine annealing, 200K iterations; the rest is
VI-Net's `config/base.yaml`: betas (0.5, 0.999), eps 1e-6, weight decay 0, WarmupCosineLR with
warm-up factor 0.001 over 2000 iterations.
"""

import math

import jax.numpy as jnp
import numpy as np

from sphere_jax.config import default_config
from sphere_jax.train import state as state_lib


def test_paper_defaults_are_vinets():
  t = default_config().train
  assert (t.learning_rate, t.num_steps, t.warmup_steps) == (1e-3, 200_000, 2000)
  assert (t.b1, t.b2, t.eps, t.weight_decay) == (0.5, 0.999, 1e-6, 0.0)


def test_schedule_at_a_few_steps():
  schedule = state_lib.warmup_cosine_schedule(default_config().train)
  hand = {
    0: 1e-3 * 0.001,  # warm-up factor 0.001, cosine 1
    1000: 1e-3 * (0.001 + 0.999 * 0.5) * 0.5 * (1 + math.cos(math.pi * 1000 / 200_000)),
    2000: 1e-3 * 0.5 * (1 + math.cos(math.pi / 100)),  # warm-up done, cosine from step 0
    100_000: 1e-3 * 0.5,
    200_000: 0.0,
  }
  for step, want in hand.items():
    np.testing.assert_allclose(float(schedule(step)), want, rtol=1e-6, atol=1e-12)


def _updates(cfg, grads, w0=0.0):
  optimizer = state_lib.make_optimizer(cfg)
  params = {"w": jnp.full((1,), w0, jnp.float32)}
  opt_state = optimizer.init(params)
  out = []
  for g in grads:
    updates, opt_state = optimizer.update({"w": jnp.full((1,), g, jnp.float32)}, opt_state, params)
    out.append(float(updates["w"][0]))
  return out


def test_adam_betas_and_eps_by_hand():
  cfg = default_config().train
  cfg.update(warmup_steps=0, num_steps=10**9, learning_rate=1.0)  # lr ~ 1 for a few steps
  lr = state_lib.warmup_cosine_schedule(cfg)
  # Gradient +1 then -1. Step 1: m_hat = 1, v_hat = 1. Step 2 with b1 = 0.5:
  # m = 0.5 * 0.5 - 0.5 = -0.25, m_hat = -0.25 / (1 - 0.25) = -1/3; v_hat = 1.
  u1, u2 = _updates(cfg, [1.0, -1.0])
  # float32 moments: v_hat = 1 to ~1e-5 only.
  np.testing.assert_allclose(u1, -float(lr(0)) / (1 + 1e-6), rtol=2e-5)
  np.testing.assert_allclose(u2, float(lr(1)) / 3 / (1 + 1e-6), rtol=2e-5)
  # eps 1e-6 is added to sqrt(v_hat): a gradient of 1e-6 moves by lr * 1e-6 / (1e-6 + 1e-6).
  (u,) = _updates(cfg, [1e-6])
  np.testing.assert_allclose(u, -0.5 * float(lr(0)), rtol=1e-3)


def test_weight_decay_is_torch_adams_coupled_l2():
  cfg = default_config().train
  cfg.update(warmup_steps=0, num_steps=10**9, learning_rate=1.0, weight_decay=0.1)
  # torch.optim.Adam: g' = g + wd * w = 0.2 enters the moments, so the first step is -lr
  # (AdamW would instead subtract lr * wd * w = 0.2).
  (u,) = _updates(cfg, [0.0], w0=2.0)
  np.testing.assert_allclose(u, -1.0 * 0.2 / (0.2 + 1e-6), rtol=1e-5)
