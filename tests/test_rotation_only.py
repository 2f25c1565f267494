"""Tests of rotation-only training (`train.ts_from`, sphere_jax/train/shared_ts.py) and of the
t/s-only stage before it (`train.stage = 'ts'`): VI-Net's two-step recipe.

The oracle for each mode is the full train step itself: the rotation branch trains on ground
truth t and s in both, so for the same parameters, batch and key its loss and its gradients
must be those of a step that also trains the t/s network, while the t/s network's weights and
statistics stay exactly as they came from the source workdir; the t/s-only step is the t/s
half of the full step (the t/s network's parameters take no gradient from the rotation loss,
and Adam updates each parameter from its own gradient alone).
"""

import json
import os

import jax
import numpy as np
import pytest
import train_worker
from flax import nnx

from sphere_jax import config as config_lib
from sphere_jax.io import checkpoint_reading
from sphere_jax.models import functional
from sphere_jax.train import loop, resume, shared_ts
from sphere_jax.train import state as state_lib
from sphere_jax.train import step as step_lib

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  return train_worker.synthetic_root(str(tmp_path_factory.getbasetemp()))


def _config(root, ts_from="", **train):
  config = train_worker.tiny_config(root, **train)
  config.loss.corr_weight = 2.0  # a weight that is not 1: the mode must keep applying it
  config.train.ts_from = ts_from
  return config


def _size(tree) -> int:
  return sum(int(np.size(x)) for x in jax.tree.leaves(tree))


def _assert_trees(a, b, **tol):
  for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b), strict=True):
    if tol:
      np.testing.assert_allclose(x, y, err_msg=jax.tree_util.keystr(path), **tol)
    else:
      assert np.array_equal(x, y), jax.tree_util.keystr(path)


def test_rotation_loss_and_gradients_are_those_of_the_full_step(root):
  full = _config(root)
  rot = _config(root, ts_from="(a source; compute_losses only reads that one is set)")
  model_def, state, _ = state_lib.create_train_state(full, state_lib.build_model(full))
  batch = train_worker.pipeline_batches(root, 1)[0]

  def loss_and_grads(config):
    def loss(params, batch, key):
      model = functional.merge_model(model_def, params, state.frozen, state.batch_stats)
      nnx.reseed(model, dropout=jax.random.PRNGKey(5))
      total, terms, _ = step_lib.compute_losses(model, batch, key, config)
      return total, terms

    fn = jax.jit(jax.value_and_grad(loss, has_aux=True))
    return jax.device_get(fn(state.params, batch, jax.random.PRNGKey(3)))

  (total_f, terms_f), grads_f = loss_and_grads(full)
  (total_r, terms_r), grads_r = loss_and_grads(rot)

  assert sorted(terms_f) == ["corr", "s", "t"] and sorted(terms_r) == ["corr"]
  np.testing.assert_allclose(terms_r["corr"], terms_f["corr"], rtol=1e-6)
  np.testing.assert_allclose(total_r, 2.0 * terms_r["corr"], rtol=1e-7)  # the rotation loss alone
  assert total_f > total_r + 1e-3  # the full step does add the t/s terms
  # Same rotation gradients; the t/s network gets none in the mode (it has some in the full step).
  _assert_trees(grads_r["rotation"], grads_f["rotation"], rtol=1e-5, atol=1e-8)
  assert all(not np.any(g) for g in jax.tree.leaves(grads_r["ts"]))
  assert any(np.any(g) for g in jax.tree.leaves(grads_f["ts"]))


def test_a_step_updates_the_rotation_network_as_the_full_step_and_leaves_ts_alone(root):
  full = _config(root)
  rot = _config(root, ts_from="(unused by the step)")
  model_def, state_f, opt_f = state_lib.create_train_state(full, state_lib.build_model(full))
  _, state_r, opt_r = state_lib.create_train_state(rot, state_lib.build_model(rot))
  _assert_trees(state_r.params, state_f.params)  # the same seed: the same start
  n_all, n_ts = _size(state_f.params), _size(state_f.params["ts"])
  # No Adam moments for the t/s network: both states hold 2 moments per trained weight and the
  # same step counters, the mode's over the rotation network only.
  counters = _size(state_f.opt_state) - 2 * n_all
  assert _size(state_r.opt_state) == 2 * (n_all - n_ts) + counters

  batch = train_worker.pipeline_batches(root, 1)[0]
  new_f, metrics_f = step_lib.make_train_step(model_def, opt_f, full, donate=False)(state_f, batch)
  new_r, metrics_r = step_lib.make_train_step(model_def, opt_r, rot, donate=False)(state_r, batch)
  new_f, new_r, state_r = jax.device_get((new_f, new_r, state_r))

  assert "t" not in metrics_r and "s" not in metrics_r and "t" in metrics_f
  np.testing.assert_allclose(metrics_r["loss"], 2.0 * metrics_r["corr"], rtol=1e-7)
  np.testing.assert_allclose(metrics_r["corr"], metrics_f["corr"], rtol=1e-6)
  # t/s weights and BatchNorm statistics untouched; rotation network updated as in the full step.
  _assert_trees(new_r.params["ts"], state_r.params["ts"])
  _assert_trees(new_r.batch_stats["ts"], state_r.batch_stats["ts"])
  assert not any(
    np.array_equal(a, b)
    for a, b in zip(jax.tree.leaves(new_f.params["ts"]), jax.tree.leaves(state_r.params["ts"]))
    if np.size(a) > 1
  )  # (while the full step does move every t/s weight matrix)
  step_r = jax.tree.map(np.subtract, new_r.params["rotation"], state_r.params["rotation"])
  step_f = jax.tree.map(np.subtract, new_f.params["rotation"], state_r.params["rotation"])
  _assert_trees(step_r, step_f, rtol=1e-3, atol=1e-12)
  assert any(np.any(d) for d in jax.tree.leaves(step_r))
  _assert_trees(new_r.batch_stats["rotation"], new_f.batch_stats["rotation"], rtol=1e-6)


def test_ts_differences_name_the_fields_of_the_ts_network(root):
  ours = _config(root)
  theirs = _config(root)
  theirs.model.tsnet.grouping = "segment"  # the same numbers: not a difference
  theirs.model.width = 64  # the rotation network may differ: that is the study's point
  theirs.loss.name = "l1"
  assert shared_ts.ts_differences(ours, theirs) == []
  ours.model.tsnet.grouping, theirs.model.tsnet.grouping = "knn", "knn_dense"  # kNN's layouts
  assert shared_ts.ts_differences(ours, theirs) == []
  theirs.model.tsnet.grouping = "dense"  # another neighbourhood: other numbers
  theirs.model.tsnet.head_mlp = (8, 4)
  theirs.data.num_points = 64
  theirs.model.num_classes = 5
  assert shared_ts.ts_differences(ours, theirs) == [
    "  data.num_points: 128 here, 64 in the source",
    "  model.num_classes: 6 here, 5 in the source",
    "  model.tsnet.grouping: 'knn' here, 'dense' in the source",
    "  model.tsnet.head_mlp: [256, 128] here, [8, 4] in the source",
  ]


def test_sources_that_cannot_give_a_ts_network_are_refused(root, tmp_path):
  missing = str(tmp_path / "nothing")
  with pytest.raises(shared_ts.SharedTSError, match=r"train.ts_from='.*nothing'.*config.json"):
    shared_ts.check_source(_config(root, ts_from=missing))
  own = str(tmp_path / "own")
  with pytest.raises(shared_ts.SharedTSError, match="this run's own workdir"):
    shared_ts.check_source(_config(root, ts_from=own), own)

  unfinished = str(tmp_path / "unfinished")
  config_lib.write_config(_config(root), unfinished)
  os.makedirs(os.path.join(unfinished, "checkpoints", "4"))
  with pytest.raises(shared_ts.SharedTSError, match=r"no final checkpoint .*/checkpoints/8 "
                     r"\(found steps \[4\]\)"):  # fmt: skip
    shared_ts.check_source(_config(root, ts_from=unfinished))

  other = _config(root)
  other.model.tsnet.dropout = 0.5
  config_lib.write_config(other, str(tmp_path / "other"))
  with pytest.raises(shared_ts.SharedTSError, match=r"model.tsnet.dropout: 0.2 here, 0.5"):
    shared_ts.check_source(_config(root, ts_from=str(tmp_path / "other")))


def test_config_field_is_validated_and_fixed_on_resume(root):
  bad = _config(root).to_dict()  # a config.json's dict: ConfigDict itself refuses an int here
  bad["train"]["ts_from"] = 3
  with pytest.raises(config_lib.ConfigError, match=r"train.ts_from=3: expected a string"):
    config_lib.validate(bad)
  saved = _config(root)
  with pytest.raises(resume.ResumeError, match=r"train.ts_from: '' -> 'workdirs/base'"):
    resume.resumed_config(saved, {"train.ts_from": "workdirs/base"})


def _weights(workdir: str, step: int):
  config = config_lib.read_config(workdir)
  rotation = state_lib.builds_rotation(config)
  _, abstract = functional.abstract_model(config.model, rotation=rotation)
  sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  target = checkpoint_reading.abstract_like(
    dict(zip(checkpoint_reading.WEIGHT_ENTRIES, abstract)), sharding
  )
  weights, _ = checkpoint_reading.restore_weights(
    os.path.join(workdir, "checkpoints"), target, step=step
  )
  return jax.device_get(weights)


def test_a_rotation_only_run_carries_the_source_ts_network(root, tmp_path):
  from sphere_jax.inference import Predictor

  source = str(tmp_path / "base")
  loop.train(_config(root), source, progress=False)

  # Another rotation network (fewer cells, another loss, another seed) on the same t/s net.
  config = _config(root, ts_from=source, num_steps=6)
  config.model.nside, config.loss.name, config.seed = 1, "l1", 7
  run = str(tmp_path / "run")
  loop.train(config, run, stop_after=4, progress=False)  # a run cut after its step-4 save
  # Its resume restores the optimizer state of the rotation network alone from the run's own
  # checkpoint, and needs the source no more.
  os.rename(source, source + "-away")
  loop.train(config, run, resume=True, progress=False)
  os.rename(source + "-away", source)

  src, got = _weights(source, 8), _weights(run, 6)
  _assert_trees(got["params"]["ts"], src["params"]["ts"])
  _assert_trees(got["batch_stats"]["ts"], src["batch_stats"]["ts"])
  with open(os.path.join(run, shared_ts.RECORD)) as f:
    record = json.load(f)
  assert record["ts_from"] == os.path.abspath(source) and record["step"] == 8
  assert record["sha256"] == shared_ts.weights_digest(src["params"]["ts"], src["batch_stats"]["ts"])
  with open(os.path.join(run, "metrics.jsonl")) as f:
    rows = [json.loads(line) for line in f]
  assert rows and all("corr" in r and "t" not in r and "s" not in r for r in rows)
  Predictor.from_checkpoint(run)  # reads as any workdir

  # A t/s network of another shape is refused before the workdir is written.
  other = _config(root, ts_from=source)
  other.model.tsnet.head_mlp = (16, 8)
  refused = str(tmp_path / "refused")
  with pytest.raises(shared_ts.SharedTSError, match=r"model.tsnet.head_mlp"):
    loop.train(other, refused, progress=False)
  assert not os.path.exists(os.path.join(refused, "config.json"))


def test_a_study_takes_the_mode_as_a_fixed_override():
  """`--config.train.ts_from=DIR` reaches every run's train.py flags, the base row's too."""
  from sphere_jax.study import plan

  study, config = plan.make_plan(
    "configs/synthetic.py", ["train.ts_from=studies/ts_base"], ["loss=l1,l2"], [1, 2], True
  )
  assert config.train.ts_from == "studies/ts_base"
  assert study["sets"] == [["train.ts_from", "studies/ts_base"]]
  assert [r["name"] for r in study["runs"]] == [
    "base/seed1", "base/seed2", "loss.name=l1/seed1", "loss.name=l1/seed2",
    "loss.name=l2/seed1", "loss.name=l2/seed2",
  ]  # fmt: skip


def test_a_study_table_names_the_frozen_ts_network_of_its_runs(tmp_path):
  from sphere_jax.study import plan, table

  assert table.TS_RECORD == shared_ts.RECORD
  runs = [plan.RunSpec(v, (), 1) for v in ("base", "loss.name=l1", "loss.name=l2")]
  for run, digest in zip(runs[:2], ("ab" * 32, "cd" * 32)):
    shared_ts.write_record(str(tmp_path / run.name), {"ts_from": "/b", "step": 8, "sha256": digest})
  found = table.ts_networks(str(tmp_path), runs)  # the third run has no record (not trained)
  assert sorted(found) == ["base/seed1", "loss.name=l1/seed1"]
  assert table._ts_lines(found, 3) == [
    "Rotation-only: runs base/seed1 on the frozen t/s network of `/b` step 8 "
    "(sha256 abababababab).",
    "Rotation-only: runs loss.name=l1/seed1 on the frozen t/s network of `/b` step 8 "
    "(sha256 cdcdcdcdcdcd).",
  ]
  del found["loss.name=l1/seed1"]
  assert table._ts_lines(found, 3) == [
    "Rotation-only: 1 of 3 runs on the frozen t/s network of `/b` step 8 (sha256 abababababab)."
  ]


def test_a_ts_only_step_is_the_ts_half_of_the_full_step(root):
  full = _config(root)
  ts = _config(root, stage="ts")
  model_def_f, state_f, opt_f = state_lib.create_train_state(full, state_lib.build_model(full))
  model_def_t, state_t, opt_t = state_lib.create_train_state(ts, state_lib.build_model(ts))
  # No rotation network and no DINOv2: the t/s network's weights are the whole state.
  assert list(state_t.params) == ["ts"] and not jax.tree.leaves(state_t.frozen)
  assert _size(state_t.params) == _size(state_f.params["ts"])
  state_t = shared_ts.with_ts(state_t, state_f.params["ts"], state_f.batch_stats["ts"])

  batch = train_worker.pipeline_batches(root, 1)[0]
  step_f = step_lib.make_train_step(model_def_f, opt_f, full, donate=False)
  step_t = step_lib.make_train_step(model_def_t, opt_t, ts, donate=False)
  (new_f, metrics_f), (new_t, metrics_t) = step_f(state_f, batch), step_t(state_t, batch)
  new_f, new_t = jax.device_get((new_f, new_t))
  assert "corr" not in metrics_t and "nocs_angle_deg" not in metrics_t
  for term in ("t", "s"):
    np.testing.assert_allclose(metrics_t[term], metrics_f[term], rtol=1e-6)
  np.testing.assert_allclose(metrics_t["loss"], metrics_t["t"] + metrics_t["s"], rtol=1e-6)
  _assert_trees(new_t.params["ts"], new_f.params["ts"], rtol=1e-4, atol=1e-7)
  _assert_trees(new_t.batch_stats["ts"], new_f.batch_stats["ts"], rtol=1e-5, atol=1e-7)
  assert any(np.any(a != b) for a, b in zip(jax.tree.leaves(new_t.params["ts"]),
                                            jax.tree.leaves(state_t.params["ts"])))  # fmt: skip


def test_the_two_step_recipe_runs_end_to_end(root, tmp_path):
  """configs/synthetic.py:size=tiny,stage=ts, then a rotation run on its frozen t/s network."""
  from sphere_jax.inference import Predictor

  def load(arg, **train):
    config = config_lib.load_config_file(os.path.join(REPO, "configs", f"synthetic.py:{arg}"))
    config.data.root, config.data.records = root, ""
    config.train.update(train)
    return config

  ts = load("size=tiny,stage=ts", num_steps=4)
  assert (ts.train.stage, ts.train.batch_size) == ("ts", 8)  # the preset's batch, shrunk
  step1, step2 = str(tmp_path / "stage_ts"), str(tmp_path / "rotation")
  loop.train(ts, step1, progress=False)
  with open(os.path.join(step1, "metrics.jsonl")) as f:
    rows = [json.loads(line) for line in f]
  assert rows and all("t" in r and "s" in r and "corr" not in r for r in rows)
  with pytest.raises(ValueError, match=r"t/s-only run .* --config.train.ts_from="):
    Predictor.from_checkpoint(step1)  # no rotation network to estimate poses with

  rotation = load("size=tiny", num_steps=4, ts_from=step1)
  loop.train(rotation, step2, progress=False)
  src, got = _weights(step1, 4), _weights(step2, 4)
  _assert_trees(got["params"]["ts"], src["params"]["ts"])
  _assert_trees(got["batch_stats"]["ts"], src["batch_stats"]["ts"])
  Predictor.from_checkpoint(step2)  # a workdir evaluate.py reads as any other
