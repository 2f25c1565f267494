"""The whole rotation path's equivariance on a test split, measured (not a law: see below).

For each test instance, the rotation network's input is the normalised cloud p' = (p - t) /
||s|| (t, s from the t/s net, as at inference). For rotations g of p' about its centre (the
origin of p'; colours, pixel indices and image kept), an equivariant model would give

  rotation:       R(g p') = g R(p')                       (RANSAC-Umeyama of A ~ R O)
  point features: f(g p') = f(p')                         (each group, `point_feature_groups`)
  anchors:        F(g p')[sigma_g(m)] = F(p')[m]          (cells, encoder output, NOCS)

where sigma_g(m) = cell_of(g a_m) is the cell g carries anchor m into. Two sets of g:
  * 'haar': Haar-random rotations; sigma_g is then only the nearest cell, so even an exactly
    equivariant network differs by how far g a_m falls from its cell's anchor (the grid's
    resolution), and the figures measure grid and network together;
  * 'symmetries': the grid's own symmetry group (`sphere_jax.testing.grid_symmetries`), under
    which the projection is exact, so the anchor errors are the network's alone (the position
    embedding, which breaks the law on purpose: the NOCS target R^T A depends on the anchor).

Errors: rotation angles in degrees (for y-symmetric classes the angle between y axes, as the
NOCS protocol scores them); features as relative RMS errors, ||f(g p') - f(p')|| / ||f(p')||
per instance. `measure` returns flat per-(instance, rotation) records; `equivariance_report`
summarises and writes them.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sphere_jax.data import eval_sampling
from sphere_jax.data import sample as sample_lib
from sphere_jax.data.formats import detections
from sphere_jax.geometry import procrustes
from sphere_jax.inference import model_inputs
from sphere_jax.models import pose_estimation
from sphere_jax.testing import so3, symmetries

ANCHOR_STAGES = ("cells", "encoded", "nocs")


class Instance(NamedTuple):
  """One test instance's identity: which image, which class."""

  image: str
  category: int  # 0-based
  symmetric: bool


def stage_function(model_def, *, num_hypotheses: int, sample_size: int):
  """jit(weights, inputs, g) -> dict of the rotation path's arrays for the cloud turned by g.

  Keys: each point feature group, 'cells', 'occupied', 'encoded', 'nocs', 'rotation' (B, 3, 3)
  (RANSAC-Umeyama, as inference), 'rotation_all_pairs' (Umeyama on all M pairs), 'cell_map'
  (M,) = cell_of(g a_m).
  """
  from sphere_jax.models import functional  # Flax: imported when a measurement runs

  def run(weights, inputs, g):
    points, rgb, pixel_index, image, category, seed = inputs
    model = functional.merge_model(model_def, *weights)
    model.eval()
    normalised, _, _ = pose_estimation.rotation_input(model, points, rgb, category)
    turned = normalised @ g.T.astype(normalised.dtype)
    net = model.rotation
    groups = net.point_feature_groups(turned, rgb, pixel_index, image)
    stages = net.stages(turned, rgb, pixel_index, image, category)
    rotation, _ = pose_estimation.solve_rotations(
      stages.nocs, net.anchors, seed, num_hypotheses=num_hypotheses, sample_size=sample_size
    )
    anchors = jnp.asarray(net.grid.anchors)
    # The least-squares fit on all M pairs: order-free, so it separates RANSAC's draws (made
    # by cell index, so a permutation of the cells changes them) from the network itself.
    all_pairs = jax.vmap(lambda o: procrustes.umeyama(o, anchors).rotation)(stages.nocs)
    cell_map = net.grid.cell_of(anchors @ g.T.astype(anchors.dtype))
    return {
      **{f"feature:{k}": v for k, v in groups.items()},
      "cells": stages.cells,
      "occupied": stages.occupied,
      "encoded": stages.encoded,
      "nocs": stages.nocs,
      "rotation": rotation,
      "rotation_all_pairs": all_pairs,
      "cell_map": cell_map,
    }

  return jax.jit(run)


def without_position_embedding(predictor):
  """The same Predictor with the encoder's position embedding set to 0 (a control: the rotation
  network is then exactly permutation-equivariant under the grid's symmetries)."""
  from sphere_jax.inference import Predictor

  params, frozen, batch_stats = predictor.weights
  zero = lambda path, x: jnp.zeros_like(x) if "pos_embed" in jax.tree_util.keystr(path) else x
  params = jax.tree_util.tree_map_with_path(zero, params)
  config, model_def = predictor.config, predictor.model_def
  return Predictor(config, model_def, params, frozen, batch_stats, seed=predictor.seed)


def _relative(moved: np.ndarray, base: np.ndarray) -> np.ndarray:
  """Per instance ||moved - base|| / ||base|| over every axis but the first (0 when both 0)."""
  axes = tuple(range(1, base.ndim))
  diff = np.sqrt(np.sum((moved.astype(np.float64) - base) ** 2, axis=axes))
  norm = np.sqrt(np.sum(base.astype(np.float64) ** 2, axis=axes))
  return np.where(norm > 0, diff / np.where(norm > 0, norm, 1.0), np.where(diff > 0, np.inf, 0.0))


def compare(base: dict, turned: dict, g: np.ndarray, symmetric: np.ndarray) -> dict:
  """Per-instance figures of one rotation g (module docstring); arrays of shape (B,)."""
  want = g @ base["rotation"].astype(np.float64)
  got = turned["rotation"].astype(np.float64)
  full = so3.rotation_angle(got, want)
  out = {
    "rotation_full_deg": full,
    "rotation_deg": np.where(symmetric, so3.axis_direction_angle(got, want), full),
  }
  want = g @ base["rotation_all_pairs"].astype(np.float64)
  got = turned["rotation_all_pairs"].astype(np.float64)
  out["rotation_all_pairs_deg"] = np.where(
    symmetric, so3.axis_direction_angle(got, want), so3.rotation_angle(got, want)
  )
  for key in base:
    if key.startswith("feature:"):
      out[key] = _relative(turned[key], base[key])
  sigma = turned["cell_map"]
  for stage in ANCHOR_STAGES:
    out[f"anchor:{stage}"] = _relative(turned[stage][:, sigma], base[stage])
  out["occupancy_agreement"] = np.mean(turned["occupied"][:, sigma] == base["occupied"], axis=1)
  return out


def test_samples(config, source, *, max_images: int | None, seed: int):
  """(samples, instances) of the test split: every valid detection, sampled as evaluate.py."""
  samples, instances = [], []
  num = len(source) if not max_images else min(max_images, len(source))
  for i in range(num):
    image = source[i]
    for j in np.flatnonzero(image.valid):
      record = detections.detection_record(image, int(j))
      s = eval_sampling.sample_for_eval(
        record, config.data.num_points, config.model.crop_size, seed
      )
      if s is not None:
        samples.append(s)
        instances.append(Instance(image.name, int(s.category), bool(s.symmetric)))
  return samples, instances


def measure(
  predictor, samples, instances, *, num_rotations: int = 8, seed: int = 0, progress=None, fn=None
) -> dict:
  """Figures of every instance under Haar rotations and under the grid's symmetries.

  Args:
    predictor: `inference.Predictor` (trained, or random weights built around a config).
    samples: test `Sample`s; instances: their `Instance`s.
    num_rotations: Haar rotations per batch of instances (the same g for a batch).
    progress: optional callable(done, total) per batch.
    fn: the predictor's `stage_function`, if the caller has it compiled already.

  Returns:
    {'haar': records, 'symmetries': records, 'grid': {...}}, records a dict of equal-length
    lists: 'instance' (index), 'rotation_index', one list per figure of `compare`.
  """
  config = predictor.config
  if fn is None:
    fn = stage_function(
      predictor.model_def,
      num_hypotheses=int(config.eval.ransac_hypotheses),
      sample_size=int(config.eval.ransac_sample_size),
    )
  from sphere_jax.models import build

  grid = build.grid(config.model)
  group = symmetries.grid_symmetries(grid)
  batch = predictor.batch_size
  pad = sample_lib.empty_sample(len(samples[0].points), samples[0].image.shape[0])
  records = {"haar": _Records(), "symmetries": _Records()}
  starts = range(0, len(samples), batch)
  for done, start in enumerate(starts):
    chunk = samples[start : start + batch]
    inputs = model_inputs(chunk + [pad] * (batch - len(chunk)), predictor.seed)
    symmetric = np.array([s.symmetric for s in chunk], bool)
    run = functools.partial(_host, fn, predictor.weights, inputs, len(chunk))
    base = run(np.eye(3))
    haar = so3.haar_rotations(num_rotations, seed=seed * 100_003 + start)
    for k, g in enumerate(haar):
      records["haar"].add(compare(base, run(g), g, symmetric), start, k)
    for k, element in enumerate(group[1:], start=1):
      turned = run(element.rotation)
      if not np.array_equal(turned["cell_map"], element.permutation):
        raise AssertionError(f"{grid.name}: cell_of(g a) is not the permutation of {element.name}")
      records["symmetries"].add(compare(base, turned, element.rotation, symmetric), start, k)
    if progress is not None:
      progress(done + 1, len(starts))
  return {
    "haar": records["haar"].data,
    "symmetries": records["symmetries"].data,
    "grid": {
      "name": grid.name,
      "cells": grid.num_cells,
      "symmetries": [e.name for e in group],
    },
  }


def _host(fn, weights, inputs, count: int, g: np.ndarray) -> dict:
  out = jax.device_get(fn(weights, inputs, jnp.asarray(g, jnp.float32)))
  return {k: (v if k == "cell_map" else np.asarray(v)[:count]) for k, v in out.items()}


class _Records:
  """Columns of per-(instance, rotation) figures."""

  def __init__(self):
    self.data: dict[str, list] = {}

  def add(self, figures: dict, first_instance: int, rotation_index: int) -> None:
    count = len(next(iter(figures.values())))
    self.data.setdefault("instance", []).extend(range(first_instance, first_instance + count))
    self.data.setdefault("rotation_index", []).extend([rotation_index] * count)
    for key, values in figures.items():
      self.data.setdefault(key, []).extend(float(v) for v in values)
