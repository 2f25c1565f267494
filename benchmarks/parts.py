"""The measurements of bench.py beyond the whole train step: components, scaling, attention
memory, the input pipeline, and the markdown summary."""

import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from sphere_jax.config import variants
from sphere_jax.geometry import pointops, procrustes, projection
from sphere_jax.models.encoder import SphericalEncoder
from sphere_jax.train import state as state_lib
from sphere_jax.train import step as step_lib


def quick_config(config):
  """A small variant of any config: the `size=quick` preset (`FILE:size=quick`) on a copy."""
  c = config.copy_and_resolve_references()
  variants.quick(c)
  return c


def timed(fn, steps: int, warmup: int = 1) -> float:
  """Median seconds of fn() (which must block) over `steps` calls after `warmup`."""
  for _ in range(warmup):
    fn()
  times = []
  for _ in range(steps):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return float(np.median(times))


def _measure(fn, args, steps) -> dict:
  """Compile time, median run time, XLA FLOPs and temp memory of jax.jit(fn)(*args)."""
  start = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - start
  sec = timed(lambda: jax.block_until_ready(compiled(*args)), steps)
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, list | tuple) else cost or {}
  mem = compiled.memory_analysis()
  return {
    "compile_s": compile_s,
    "seconds": sec,
    "flops": float(cost.get("flops", 0.0)),
    "temp_mb": mem.temp_size_in_bytes / 2**20 if mem is not None else None,
  }


def _module_fn(module, call, grad: bool):
  """(fn, (params, rest)): module's call as a pure function; grad: d(sum of squares)/d params."""
  graphdef, params, rest = nnx.split(module, nnx.Param, ...)

  def forward(params, rest, *args):
    return call(nnx.merge(graphdef, params, rest, copy=True), *args)

  if not grad:
    return forward, (params, rest)

  def grad_fn(params, rest, *args):
    # The train step's pattern: the non-differentiated state is closed over inside the grad.
    def loss(p):
      out = forward(p, rest, *args)
      return sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree.leaves(out))

    return jax.grad(loss)(params)

  return grad_fn, (params, rest)


def _fps_and_ball_query(xyz, npoints, radii, nsamples):
  """The index work of one PointNet++ (all SA levels): FPS, distance matrices, ball queries."""
  out = []
  for npoint, level_radii in zip(npoints, radii):
    idx = jax.vmap(lambda p, n=npoint: pointops.farthest_point_sample(p, n))(xyz)
    centres = jnp.take_along_axis(xyz, idx[..., None], axis=1)
    sq = jax.vmap(pointops.pairwise_sq_dists)(centres, xyz)
    for r, k in zip(level_radii, nsamples):
      out.append(jax.vmap(lambda d, r=r, k=k: pointops.ball_query_from_sq_dists(d, r, k))(sq))
    xyz = centres
  return out


def components(config, batch_size: int, steps: int, batch) -> dict:
  """Each part of the step jitted alone on the step's shapes (train mode)."""
  model = state_lib.build_model(config)
  rot, cfg = model.rotation, config.model
  b = jax.device_put(batch)
  points = step_lib.normalize_for_rotation(b.points, b.translation, b.size)
  key = jax.random.PRNGKey(0)
  n, c, m = points.shape[1], cfg.width, rot.num_cells
  feats = jax.random.normal(key, (batch_size, n, c), jnp.float32)
  cells = jax.random.normal(key, (batch_size, m, c), jnp.float32)
  out = {}
  if rot.image_backbone is not None:
    fn, state = _module_fn(rot.image_backbone, lambda mod, im: mod(im), grad=False)
    out["dinov2"] = _measure(fn, (*state, b.image), steps)
  if rot.point_backbone is not None:
    fn, state = _module_fn(rot.point_backbone, lambda mod, p, q: mod(p, q), grad=True)
    out["colorpointnet2"] = _measure(fn, (*state, points, b.rgb), steps)
    p = cfg.pointnet2
    fps = functools.partial(
      _fps_and_ball_query,
      npoints=tuple(p.npoints),
      radii=tuple(tuple(r) for r in p.radii),
      nsamples=tuple(p.nsamples),
    )
    out["fps_ballquery"] = _measure(fps, (points,), steps)

  project = functools.partial(projection.project_to_cells, num_cells=m, max_radius=rot.max_radius)

  def projection_grad(points, feats):
    ids = jax.vmap(rot.grid.cell_of)(points)
    return jax.grad(lambda f: jnp.sum(jax.vmap(project)(points, f, ids)[0] ** 2))(feats)

  out["projection"] = _measure(projection_grad, (points, feats), steps)
  fn, state = _module_fn(rot.encoder, lambda mod, x: mod(x), grad=True)
  out["encoder"] = _measure(fn, (*state, cells), steps)
  head = lambda mod, x: mod.head_out(jax.nn.gelu(mod.head_hidden(x)))
  fn, state = _module_fn(rot, head, grad=True)
  out["head"] = _measure(fn, (*state, cells), steps)
  centred = b.points - jnp.mean(b.points, axis=1, keepdims=True)
  fn, state = _module_fn(model.ts, lambda mod, p, q, k: mod(p, q, k), grad=True)
  out["tsnet"] = _measure(fn, (*state, centred, b.rgb, b.category), steps)
  e = config.eval
  solve = functools.partial(
    procrustes.ransac_umeyama, num_hypotheses=e.ransac_hypotheses, sample_size=e.ransac_sample_size
  )
  nocs = jnp.broadcast_to(rot.anchors, (batch_size, m, 3))

  def ransac(keys, nocs):
    return jax.vmap(solve)(keys, nocs, nocs)[1]

  out["ransac"] = _measure(ransac, (jax.random.split(key, batch_size), nocs), steps)
  return out


def train_step_figures(config, batch_size: int, steps: int, fake_batch) -> dict:
  """Compile s, step s and compiled memory of the full train step of a config."""
  model = state_lib.build_model(config)
  model_def, state, optimizer = state_lib.create_train_state(config, model)
  data = jax.device_put(fake_batch(config, batch_size))
  fn = step_lib.make_train_step(model_def, optimizer, config)
  start = time.perf_counter()
  compiled = fn.lower(state, data).compile()
  compile_s = time.perf_counter() - start
  holder = [state]

  def one():
    holder[0], metrics = compiled(holder[0], data)
    jax.block_until_ready(metrics)

  sec = timed(one, steps)
  mem = compiled.memory_analysis()
  loss = float(compiled(holder[0], data)[1]["loss"])
  return {
    "compile_s": compile_s,
    "step_s": sec,
    "temp_mb": mem.temp_size_in_bytes / 2**20,
    "args_mb": mem.argument_size_in_bytes / 2**20,
    "loss_finite": bool(np.isfinite(loss)),
  }


def scaling(config, batch_size, steps, points, nsides, fake_batch) -> dict:
  out = {"num_points": {}, "nside": {}}
  for n in points:
    c = config.copy_and_resolve_references()
    c.data.num_points = n
    out["num_points"][n] = train_step_figures(c, batch_size, steps, fake_batch)
  for s in nsides:
    c = config.copy_and_resolve_references()
    c.model.nside = s
    out["nside"][s] = train_step_figures(c, batch_size, steps, fake_batch)
  return out


def attention_memory(config, batch_size, nsides, quick, fake_batch) -> dict:
  """Encoder-alone compiled memory (forward + backward) per attention kind and nside; plus a
  few full chunked train steps at the two largest nsides."""
  cfg = config.model
  out = {"encoder_temp_mb": {}, "encoder_step_s": {}, "chunked_train": {}}
  for name in ("softmax", "chunked", "linear"):
    out["encoder_temp_mb"][name], out["encoder_step_s"][name] = {}, {}
    for nside in nsides:
      m = 12 * nside * nside
      enc = SphericalEncoder(
        m,
        cfg.width,
        cfg.num_layers,
        cfg.num_heads,
        cfg.mlp_ratio,
        attention_name=name,
        attention_chunk=cfg.attention_chunk,
        rngs=nnx.Rngs(0),
      )
      fn, state = _module_fn(enc, lambda mod, x: mod(x), grad=True)
      x = jnp.ones((batch_size, m, cfg.width), jnp.float32)
      compiled = jax.jit(fn).lower(*state, x).compile()
      mem = compiled.memory_analysis()
      out["encoder_temp_mb"][name][nside] = mem.temp_size_in_bytes / 2**20
      big = name == "softmax" and m > 4000  # 12,288^2 logits: compiled for memory, not run
      if not big:
        out["encoder_step_s"][name][nside] = timed(
          lambda c=compiled, s=state, x=x: jax.block_until_ready(c(*s, x)), 1
        )
  for nside in [] if quick else nsides[-2:]:
    c = config.copy_and_resolve_references()
    c.model.nside = nside
    c.model.attention = "chunked"
    out["chunked_train"][nside] = train_step_figures(c, batch_size, 1 if quick else 2, fake_batch)
  return out


def pipeline(config, root: str, *, generate: bool, quick: bool) -> dict:
  """Training samples/s on one core (one process, no workers): PNG reader vs record shards."""
  from sphere_jax.data import augment, records
  from sphere_jax.data import pipeline as pipeline_lib
  from sphere_jax.data import sample as sample_lib
  from sphere_jax.data.formats import nocs
  from sphere_jax.synthetic.dataset import generate as generate_synthetic

  if generate:
    generate_synthetic(root, 12 if quick else 40, 0, seed=0, workers=1)
  png = nocs.NocsTrainSource(root, "camera")
  rec_root = os.path.join(root, "records_bench")
  start = time.perf_counter()
  info = records.write_records(png, rec_root)
  write_s = time.perf_counter() - start
  rec = records.RecordSource(rec_root)
  n, s, cfg = config.data.num_points, config.model.crop_size, config.augment
  out = {"instances": len(rec), "write_s": write_s, "records_mb": _folder_mb(rec_root)}
  for name, source in (("png", png), ("records", rec)):
    rng, done = np.random.default_rng(0), 0
    source[0]  # opens files / imports outside the timing
    start = time.perf_counter()
    for _ in range(1 if name == "png" else 3):
      for i in range(len(source)):
        record = source[i]
        if record is not None:
          augment.augment_train(sample_lib.sample_instance(record, n, s, rng), rng, cfg)
          done += 1
    out[f"{name}_samples_per_s_per_core"] = done / (time.perf_counter() - start)
  ds = pipeline_lib.make_train_dataset(
    [rec], num_points=n, crop_size=s, batch_size=8, seed=0, num_workers=0
  )
  batch = next(iter(ds))
  out["records_through_make_train_dataset"] = list(batch.points.shape)
  out["records_skipped_at_write"] = info["skipped"]
  return out


def _folder_mb(path: str) -> float:
  return sum(os.path.getsize(os.path.join(path, f)) for f in os.listdir(path)) / 2**20


def _fmt(v, digits=3):
  if v is None:
    return "-"
  if isinstance(v, float):
    return f"{v:.{digits}g}"
  return str(v)


def markdown(r: dict) -> str:
  """The summary table of a results dict, without train and infer (their tables compare)."""
  rows = [("device", r["device"]), ("config", f"{r['config']} (batch {r['batch']})")]
  if "matmul" in r:
    rows.append(("float32 matmul peak (GFLOP/s)", _fmt(r["matmul"]["flops_per_s"] / 1e9)))
  # train and infer: per variant, in old_new.comparison_table.
  if "components" in r:
    for name, v in r["components"].items():
      rows.append(
        (f"component {name}: s (GFLOP)", f"{_fmt(v['seconds'])} ({_fmt(v['flops'] / 1e9)})")
      )
  if "scaling" in r:
    for axis, runs in r["scaling"].items():
      for k, v in runs.items():
        rows.append(
          (f"scaling {axis}={k}: step s / temp MiB", f"{_fmt(v['step_s'])} / {_fmt(v['temp_mb'])}")
        )
  if "attention" in r:
    for name, per in r["attention"]["encoder_temp_mb"].items():
      rows.append(
        (
          f"encoder temp MiB, {name}, nside " + "/".join(map(str, per)),
          " / ".join(_fmt(v) for v in per.values()),
        )
      )
    for k, v in r["attention"]["chunked_train"].items():
      rows.append(
        (
          f"chunked train nside {k}: step s / temp MiB",
          f"{_fmt(v['step_s'])} / {_fmt(v['temp_mb'])}",
        )
      )
  if "pipeline" in r:
    p = r["pipeline"]
    rows += [
      ("pipeline: PNG samples/s/core", _fmt(p["png_samples_per_s_per_core"])),
      ("pipeline: record samples/s/core", _fmt(p["records_samples_per_s_per_core"])),
    ]
  width = max(len(a) for a, _ in rows)
  lines = [f"| {'figure'.ljust(width)} | value |", f"|{'-' * (width + 2)}|-------|"]
  lines += [f"| {a.ljust(width)} | {b} |" for a, b in rows]
  return "\n".join(lines)
