"""Tests of sphere_jax/train/state.py and step.py: the schedule, Adam, and the non-finite guard."""

import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import train_worker

from sphere_jax.train import parallel
from sphere_jax.train import state as state_lib
from sphere_jax.train import step as step_lib


def _vinet_lr(it: int, base: float, warmup: int, total: int) -> float:
  """gorilla-core WarmupCosineLR (VI-Net), float64: linear warm-up factor times the cosine."""
  alpha = it / warmup
  warm = 0.001 * (1 - alpha) + alpha if it < warmup else 1.0
  return base * warm * 0.5 * (1.0 + math.cos(math.pi * it / total))


def _train_cfg(**kw) -> ml_collections.ConfigDict:
  cfg = ml_collections.ConfigDict(
    dict(num_steps=200_000, warmup_steps=2000, learning_rate=1e-3, b1=0.9, b2=0.999)
  )
  cfg.update(kw)
  return cfg


def test_schedule_matches_vinet_formula():
  cfg = _train_cfg()
  schedule = state_lib.warmup_cosine_schedule(cfg)
  for it in (0, 1, 7, 999, 1999, 2000, 2001, 50_000, 100_000, 150_000, 199_999, 200_000):
    want = _vinet_lr(it, 1e-3, 2000, 200_000)
    np.testing.assert_allclose(float(schedule(it)), want, rtol=2e-6, atol=1e-12, err_msg=f"{it}")
  # The cosine runs from step 0: just after the warm-up it is already below the base rate.
  assert float(schedule(2000)) < 1e-3 * 0.5 * (1 + math.cos(math.pi * 1999 / 200_000)) + 1e-12


def test_optimizer_steps_with_the_schedule():
  """Adam with a constant gradient moves by lr(k) * g / (|g| + eps) at its k-th update."""
  cfg = _train_cfg(num_steps=10, warmup_steps=4, learning_rate=0.5)
  optimizer = state_lib.make_optimizer(cfg)
  params = {"w": jnp.zeros(3)}
  grads = {"w": jnp.array([2.0, -1.0, 0.5])}
  opt_state = optimizer.init(params)
  for k in range(10):
    updates, opt_state = optimizer.update(grads, opt_state, params)
    want = -_vinet_lr(k, 0.5, 4, 10) * np.sign(np.asarray(grads["w"]))
    # float32 moment estimates: m_hat and sqrt(v_hat) equal |g| to ~1e-5 only.
    np.testing.assert_allclose(np.asarray(updates["w"]), want, rtol=1e-4, atol=1e-9)


def test_normalize_for_rotation_matches_numpy():
  rng = np.random.default_rng(0)
  points = rng.normal(size=(2, 5, 3)).astype(np.float32)
  t, s = rng.normal(size=(2, 3)), rng.uniform(0.1, 0.3, size=(2, 3))
  dt, ds = rng.uniform(-0.02, 0.02, size=(2, 3)), rng.uniform(0.8, 1.2, size=2)
  got = step_lib.normalize_for_rotation(
    *(jnp.asarray(a, jnp.float32) for a in (points, t, s)),
    jnp.asarray(dt, jnp.float32),
    jnp.asarray(ds, jnp.float32),
  )
  want = np.stack([(points[b] - t[b] - dt[b]) / np.linalg.norm(s[b]) * ds[b] for b in range(2)])
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
  # The NOCS target of anchor a is R^T a (paper eq. 7).
  rot = np.linalg.qr(rng.normal(size=(2, 3, 3)))[0]
  anchors = rng.normal(size=(4, 3))
  got = step_lib.nocs_targets(jnp.asarray(anchors), jnp.asarray(rot))
  want = np.stack([[r.T @ a for a in anchors] for r in rot])
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
  root = train_worker.synthetic_root(str(tmp_path_factory.getbasetemp()))
  config, _, state, _ = train_worker.tiny_setup(root)
  mesh, step = train_worker.tiny_step(root, 4)
  batches = train_worker.pipeline_batches(root, 2)
  return config, parallel.replicate(state, mesh), mesh, step, batches


def _equal_trees(a, b) -> bool:
  return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), a, b)))


def test_non_finite_loss_skips_the_update_and_names_the_term(setup):
  _, state0, mesh, step, (good, bad) = setup
  # A NaN ground-truth rotation makes only the correspondence target non-finite.
  rotation = bad.rotation.copy()
  rotation[3, 0, 0] = np.nan
  bad = bad._replace(rotation=rotation)

  state1, metrics = step(state0, parallel.shard_batch(good, mesh))
  assert int(state1.first_bad_step) == -1 and np.isfinite(float(metrics["loss"]))
  assert not _equal_trees(state1.params, state0.params)  # a good step does update

  state2, metrics = step(state1, parallel.shard_batch(bad, mesh))
  assert not np.isfinite(float(metrics["corr"]))
  assert int(state2.step) == 2
  assert int(state2.first_bad_step) == 1
  assert step_lib.bad_terms_names(int(state2.bad_terms)) == ["corr"]
  # The bad step changed nothing the next step would read.
  for field in ("params", "batch_stats", "opt_state"):
    assert _equal_trees(getattr(state2, field), getattr(state1, field)), field

  # After the first bad step every update is skipped (the run is to stop), and the first
  # bad step is kept.
  state3, metrics = step(state2, parallel.shard_batch(good, mesh))
  assert np.isfinite(float(metrics["loss"]))
  assert int(state3.first_bad_step) == 1 and int(state3.step) == 3
  assert _equal_trees(state3.params, state1.params)


def test_bad_terms_names():
  assert step_lib.bad_terms_names(0b001) == ["corr"]
  assert step_lib.bad_terms_names(0b110) == ["t", "s"]
  assert step_lib.bad_terms_names(0) == ["gradient"]
