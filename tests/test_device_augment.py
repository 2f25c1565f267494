"""Tests of data.device_augment: the host's colour jitter at fixed parameters, the host path's
per-image statistics in distribution, draws from the step key, and the CPU default untouched.

Oracles: `augment.apply_color_jitter` / `augment.color_jitter` and `rgb_noise.rgb_add_noise`
(the host path, NumPy/OpenCV) on real crops of the synthetic set; for the CPU default, its
batches as the code before the device ops made them (tests/fixtures/make_cpu_default_batches.py)
and the train step with the image ops on the host.
"""

import colorsys
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import train_worker
from scipy import stats

from sphere_jax.config import default_config, files
from sphere_jax.data import augment, datasets, rgb_noise
from sphere_jax.data import device_augment as da
from sphere_jax.data import sample as sample_lib
from sphere_jax.data.formats import nocs
from sphere_jax.data.types import Batch
from sphere_jax.synthetic.dataset import generate

P_MIN = 1e-3  # two-sample tests pass above this p (fixed seeds: a fixed outcome)
STRENGTHS = (0.2, 0.2, 0.2, 0.05)  # the paper configs' colour jitter
FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "cpu_default_tiny_batches.npz")


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
  """Real training samples of the synthetic set: 48 x 48 crops, 64 points."""
  root = tmp_path_factory.mktemp("syn")
  generate(str(root), 2, 0, seed=7, workers=1)
  source = nocs.NocsTrainSource(str(root), "camera")
  out = [sample_lib.sample_instance(source[i], 64, 48, np.random.default_rng(i))
         for i in range(len(source))]  # fmt: skip
  return [s for s in out if s is not None][:3]


@pytest.mark.parametrize("order", [(0, 1, 2, 3), (3, 2, 1, 0), (1, 3, 0, 2), (2, 0, 3, 1)])
def test_color_jitter_equals_the_host_op_at_fixed_parameters(samples, order):
  factors = (1.13, 0.86, 1.17, -0.04)
  for s in samples:
    image = s.image.astype(np.float32) / 255.0
    host = augment.apply_color_jitter(image, s.rgb, augment.ColorJitterParams(order, *factors))
    draw = da.JitterDraw(jnp.array(order), jnp.array(factors, jnp.float32))
    device = da.apply_color_jitter(jnp.asarray(image), jnp.asarray(s.rgb), draw, STRENGTHS)
    for h, d in zip(host, device):
      np.testing.assert_allclose(np.asarray(d), h, atol=2e-6)  # float32 rounding only


def test_a_zero_strength_leaves_its_step_out(samples):
  s = samples[0]
  image = jnp.asarray(s.image, jnp.float32) / 255.0
  draw = da.JitterDraw(jnp.array([0, 1, 2, 3]), jnp.array([1.3, 0.7, 1.2, 0.1], jnp.float32))
  out, colors = da.apply_color_jitter(image, jnp.asarray(s.rgb), draw, (0.0, 0.0, 0.0, 0.0))
  np.testing.assert_array_equal(np.asarray(out), np.asarray(image))
  np.testing.assert_array_equal(np.asarray(colors), s.rgb)


def _hue_shift(before: np.ndarray, after: np.ndarray) -> float:
  """Circular mean hue change (turns) over the pixels with some colour, colorsys as oracle."""
  hsv = lambda x: np.array([colorsys.rgb_to_hsv(*p) for p in x.reshape(-1, 3)[::7] / 255.0])
  a, b = hsv(before), hsv(after)
  keep = (a[:, 1] > 0.15) & (b[:, 1] > 0.15)
  delta = np.angle(np.mean(np.exp(2j * np.pi * (b[keep, 0] - a[keep, 0])))) / (2 * np.pi)
  return float(delta)


def _device_draws(s, n, strengths, noise, seed):
  example = lambda k: da.augment_example(k, jnp.asarray(s.image), jnp.asarray(s.rgb),
                                         jnp.asarray(s.pixel_index), strengths, noise)  # fmt: skip
  images, colors = jax.jit(jax.vmap(example))(jax.random.split(jax.random.key(seed), n))
  return np.asarray(images), np.asarray(colors)


def _host_draws(s, n, strengths, noise, seed):
  rng = np.random.default_rng(seed)
  out = []
  for _ in range(n):
    image, colors = augment.color_jitter(s.image, s.rgb, rng, *strengths)
    if noise:
      image, colors = rgb_noise.rgb_add_noise(image, colors, s.pixel_index, rng)
    out.append((image, colors))
  return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


def _statistics(s, images, colors):
  return {
    "crop mean": images.mean(axis=(1, 2, 3)),
    "crop std": images.std(axis=(1, 2, 3)),
    "hue shift": np.array([_hue_shift(s.image, im) for im in images]),
    "point colour mean": colors.mean(axis=(1, 2)),
  }


@pytest.mark.parametrize("noise", [False, True])
def test_per_image_statistics_match_the_host_path(samples, noise):
  """Kolmogorov-Smirnov, device against host, over 150 draws each on one real crop."""
  s, n = samples[1], 150
  host = _statistics(s, *_host_draws(s, n, STRENGTHS, noise, 0))
  device = _statistics(s, *_device_draws(s, n, STRENGTHS, noise, 0))
  for name in host:
    assert stats.ks_2samp(host[name], device[name]).pvalue > P_MIN, name
  if not noise:  # the test can tell: a hue range of 0.15 instead of 0.05 fails it
    wrong = _statistics(s, *_device_draws(s, n, (0.2, 0.2, 0.2, 0.15), noise, 0))
    assert stats.ks_2samp(host["hue shift"], wrong["hue shift"]).pvalue < P_MIN


def _batch(samples) -> Batch:
  from sphere_jax.data.types import stack

  return Batch(*map(jnp.asarray, stack(samples)))


def test_draws_come_from_the_step_key(samples):
  cfg = default_config().augment  # the paper's: jitter and noise on, image_ops 'device'
  assert da.device_active(cfg)
  batch, key = _batch(samples), jax.random.key(0)
  run = jax.jit(lambda k, b: da.augment_batch(k, b, cfg))
  a = run(da.augment_key(key, 5), batch)
  b = run(da.augment_key(key, 5), batch)  # a resumed run at step 5: the same draws
  c = run(da.augment_key(key, 6), batch)
  np.testing.assert_array_equal(np.asarray(a.image), np.asarray(b.image))
  np.testing.assert_array_equal(np.asarray(a.rgb), np.asarray(b.rgb))
  assert not np.array_equal(np.asarray(a.image), np.asarray(c.image))
  assert not np.array_equal(np.asarray(a.image), np.asarray(batch.image))
  # example i's draw is fold_in(key, i), whatever the batch around it
  swapped = jax.tree.map(lambda x: x[::-1], batch)
  d = run(da.augment_key(key, 5), swapped)
  assert not np.array_equal(np.asarray(d.image)[::-1], np.asarray(a.image))
  for field in ("points", "pixel_index", "rotation", "category"):
    np.testing.assert_array_equal(np.asarray(getattr(a, field)), np.asarray(getattr(batch, field)))


def test_step_key_is_the_fold_of_state_key_and_step():
  key = jax.random.key(3)
  want = jax.random.fold_in(jax.random.fold_in(key, 7), da.AUGMENT_FOLD)
  assert jnp.array_equal(jax.random.key_data(da.augment_key(key, 7)), jax.random.key_data(want))


def test_synthetic_only_noise_is_refused_on_the_device():
  c = default_config()
  c.augment.rgb_noise = "synthetic"
  with pytest.raises(ValueError, match="augment.image_ops='host'"):
    da.device_active(c.augment)
  c.augment.image_ops = "host"
  assert not da.device_active(c.augment)


def _cpu_default_tiny(base):
  config = files.load_config_file("synthetic:size=tiny")
  assert tuple(config.augment.color_jitter) == (0.0,) * 4 and config.augment.rgb_noise == "none"
  assert config.augment.image_ops == "device"
  config.data.root = train_worker.synthetic_root(base)
  config.data.records = os.path.join(base, "records")
  datasets.prepare(config)
  return config


def test_cpu_default_trains_bit_for_bit_as_before(tmp_path_factory):
  """The CPU default (zero strengths, no noise): the same batches as the code before the device
  ops (the fixture) and with the image ops on the host, and the same train step program."""
  from sphere_jax.train import parallel
  from sphere_jax.train import state as state_lib
  from sphere_jax.train import step as step_lib

  config = _cpu_default_tiny(str(tmp_path_factory.mktemp("cpu_default")))
  assert not da.device_active(config.augment)  # nothing to draw, nothing added to the step
  host = config.copy_and_resolve_references()
  host.augment.image_ops = "host"
  streams = [iter(datasets.train_dataset(c, batch_size=c.train.batch_size)) for c in (config, host)]
  batches = [[next(it) for _ in range(3)] for it in streams]
  for it in streams:
    it.close()
  want = np.load(FIXTURE)
  for i, batch in enumerate(batches[0][:2]):
    for field, value in batch._asdict().items():
      np.testing.assert_array_equal(value, want[f"b{i}_{field}"], err_msg=f"batch {i} {field}")
  for a, b in zip(*batches):
    for x, y in zip(a, b):
      np.testing.assert_array_equal(x, y)

  # The same batches into the same program: the train step with image_ops device lowers to the
  # very program it is with the image ops on the host (and was before them), so the parameters
  # after any number of steps are the same, bit for bit.
  mesh = parallel.make_mesh()
  model_def, state, optimizer = state_lib.create_train_state(config, state_lib.build_model(config))
  state, batch = parallel.replicate(state, mesh), parallel.shard_batch(batches[0][0], mesh)
  programs = [
    step_lib.make_train_step(model_def, optimizer, c).lower(state, batch).as_text()
    for c in (config, host)
  ]
  assert programs[0] == programs[1]
