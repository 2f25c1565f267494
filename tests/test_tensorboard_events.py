"""Tests of sphere_jax/io/tensorboard_events.py, read back with TensorBoard's own code.

The oracle is PyPI `tensorboard` (a test dependency): its EventAccumulator (what TensorBoard's
dashboards read, with its purge of a restarted run's stale points) and its hparams plugin
backend (what the HPARAMS tab shows). The end-to-end test trains the tiny config with train.py
and evaluates it with evaluate.py, as a user would, and reads the workdir's events.
"""

import io
import json
import os
import shutil
import time
from unittest import mock

import numpy as np
import pytest
import train_worker
from matplotlib.figure import Figure
from PIL import Image
from tensorboard import context
from tensorboard.backend.event_processing import data_provider, plugin_event_multiplexer
from tensorboard.backend.event_processing.event_accumulator import IMAGES, EventAccumulator
from tensorboard.plugins import base_plugin
from tensorboard.plugins.hparams import (
  api_pb2,
  backend_context,
  get_experiment,
  list_session_groups,
  metadata,
)

from sphere_jax.io import tensorboard_events


def _read(logdir: str) -> EventAccumulator:
  accumulator = EventAccumulator(logdir, size_guidance={IMAGES: 0})  # keep every image
  accumulator.Reload()
  return accumulator


def _points(accumulator, tag):
  return [(e.step, e.value) for e in accumulator.Scalars(tag)]


def test_scalars_come_back_at_their_steps_under_their_prefix(tmp_path):
  writer = tensorboard_events.EventWriter(str(tmp_path))
  writer.scalars(10, {"loss": 1.9976650476455688, "grad_norm": 0.0}, prefix="train")
  writer.scalars(2**40 + 3, {"loss": -84.88}, prefix="train")
  writer.scalars(7, {"IoU50": 62.5}, prefix="eval")
  writer.close()
  got = _read(str(tmp_path))
  assert sorted(got.Tags()["scalars"]) == ["eval/IoU50", "train/grad_norm", "train/loss"]
  assert _points(got, "train/loss") == [
    (10, pytest.approx(1.9976650476455688, rel=1e-7)),  # float32
    (2**40 + 3, pytest.approx(-84.88, rel=1e-7)),
  ]
  assert _points(got, "train/grad_norm") == [(10, 0.0)]
  assert _points(got, "eval/IoU50") == [(7, 62.5)]
  assert os.path.dirname(writer.path) == str(tmp_path)


def test_a_resumed_run_hides_the_points_past_its_step(tmp_path):
  earlier = tensorboard_events.EventWriter(str(tmp_path))
  for step in (10, 20, 30, 40):
    earlier.scalars(step, {"loss": float(step)}, prefix="train")
  earlier.close()
  resumed = tensorboard_events.EventWriter(str(tmp_path), resume_step=20)
  resumed.scalars(30, {"loss": 0.5}, prefix="train")
  resumed.close()
  # The earlier run's 30 and 40 are gone (TensorBoard's purge at the SessionLog START of step
  # 21); the resumed run's 30 is there.
  assert _points(_read(str(tmp_path)), "train/loss") == [(10, 10.0), (20, 20.0), (30, 0.5)]


def test_two_writers_in_one_second_keep_both_files(tmp_path):
  # tensorboardX names a file by the second and the host and opens it with "wb": without the
  # writer's own suffix the second writer would erase the first one's events.
  with mock.patch.object(time, "time", return_value=1700000000.25):
    first = tensorboard_events.EventWriter(str(tmp_path))
    second = tensorboard_events.EventWriter(str(tmp_path))
  first.scalars(1, {"a": 1.0}, prefix="train")
  second.scalars(2, {"a": 2.0}, prefix="train")
  first.close()
  second.close()
  assert first.path != second.path
  assert sorted(os.listdir(tmp_path)) == sorted(os.path.basename(w.path) for w in (first, second))
  assert _points(_read(str(tmp_path)), "train/a") == [(1, 1.0), (2, 2.0)]


def test_a_figure_is_an_image_of_its_pixels(tmp_path):
  fig = Figure(figsize=(2.0, 1.5), facecolor=(1.0, 0.0, 0.0))  # no axes: all red
  writer = tensorboard_events.EventWriter(str(tmp_path))
  writer.figure("eval/ap_curves", fig, 8, dpi=40)
  writer.close()
  (event,) = _read(str(tmp_path)).Images("eval/ap_curves")
  assert (event.step, event.width, event.height) == (8, 80, 60)  # 2 x 40, 1.5 x 40 pixels
  pixels = np.asarray(Image.open(io.BytesIO(event.encoded_image_string)).convert("RGB"))
  assert pixels.shape == (60, 80, 3) and np.all(pixels == [255, 0, 0])


def test_flat_hparams():
  config = {
    "seed": 3,
    "loss": {"name": "l2", "weights": {"t": 0.5}},
    "augment": {"scale": (0.8, 1.2), "canonicalize": True},
    "model": {"checkpoint": None, "width": np.int64(64)},
  }
  assert tensorboard_events.flat_hparams(config) == {
    "seed": 3.0,
    "loss.name": "l2",
    "loss.weights.t": 0.5,
    "augment.scale": "(0.8, 1.2)",
    "augment.canonicalize": True,
    "model.checkpoint": "None",
    "model.width": 64.0,
  }


def _hparams_tab(logdir: str):
  """What TensorBoard's HPARAMS tab gets: the experiment (hparam and metric columns) and the
  session groups (one per run: its hparams and the last value of each metric)."""
  mux = plugin_event_multiplexer.EventMultiplexer()
  mux.AddRunsFromDirectory(logdir)
  mux.Reload()
  provider = data_provider.MultiplexerDataProvider(mux, logdir)
  tb = base_plugin.TBContext(logdir=logdir, multiplexer=mux, data_provider=provider)
  backend = backend_context.Context(tb)
  ctx = context.RequestContext()
  experiment = get_experiment.Handler(ctx, backend, "", api_pb2.GetExperimentRequest()).run()
  request = api_pb2.ListSessionGroupsRequest(
    start_index=0, slice_size=10, allowed_statuses=list(api_pb2.Status.values())
  )
  groups = list_session_groups.Handler(ctx, backend, "", request).run().session_groups
  return experiment, groups


def test_hyperparameters_fill_the_hparams_tab_without_an_extra_run(tmp_path):
  runs = {"l1": {"loss": {"name": "l1"}, "seed": 1}, "l2": {"loss": {"name": "l2"}, "seed": 2}}
  for name, config in runs.items():
    writer = tensorboard_events.EventWriter(str(tmp_path / name))
    writer.hyperparameters(config)
    writer.scalars(5, {"loss": 1.0 if name == "l1" else 2.0}, prefix="train")
    writer.close()
  assert sorted(os.listdir(tmp_path)) == ["l1", "l2"]
  assert all(len(os.listdir(tmp_path / name)) == 1 for name in runs)  # one event file, no sub-run
  content = _read(str(tmp_path / "l1")).SummaryMetadata(metadata.SESSION_START_INFO_TAG)
  assert content.plugin_data.plugin_name == metadata.PLUGIN_NAME
  start = metadata.parse_session_start_info_plugin_data(content.plugin_data.content)
  assert start.hparams["loss.name"].string_value == "l1"
  assert start.hparams["seed"].number_value == 1.0

  experiment, groups = _hparams_tab(str(tmp_path))
  columns = {h.name: h for h in experiment.hparam_infos}
  assert sorted(columns) == ["loss.name", "seed"]
  assert sorted(v.string_value for v in columns["loss.name"].domain_discrete.values) == ["l1", "l2"]
  assert [m.name.tag for m in experiment.metric_infos] == ["train/loss"]
  shown = {
    g.name: (g.hparams["loss.name"].string_value, [(m.training_step, m.value) for m in
                                                   g.metric_values])
    for g in groups
  }  # fmt: skip
  assert shown == {"l1": ("l1", [(5, 1.0)]), "l2": ("l2", [(5, 2.0)])}


@pytest.mark.parametrize(
  ("out", "prefix"),
  [
    ("W/eval", "eval"),
    ("W/eval/", "eval"),
    ("W/eval_real275", "eval_real275"),
    ("W/gt masks", "eval_gt_masks"),
    ("elsewhere/eval", "eval_eval"),
  ],
)
def test_eval_prefix(tmp_path, out, prefix):
  workdir = tmp_path / "W"
  assert tensorboard_events.eval_prefix(str(workdir), str(tmp_path / out)) == prefix


@pytest.mark.slow
def test_a_default_train_then_evaluate_writes_training_and_evaluation_events(
  tmp_path_factory, capfd
):
  """train.py (the tiny config: train.tensorboard left at its default), then `evaluate.py
  --workdir`: one TensorBoard run with train/ and eval/ scalars, the config and both plots."""
  from sphere_jax.cli import evaluate

  base = str(tmp_path_factory.getbasetemp())
  workdir = str(tmp_path_factory.mktemp("tb") / "run")
  shutil.copytree(train_worker.trained_workdir(base), workdir)  # the shared run stays as it is
  assert evaluate.main(["--workdir", workdir, "--overlays", "0"]) == 0
  out, err = capfd.readouterr()
  assert "TensorBoard: eval/... at step 8" in out
  assert "\r" not in out + err  # redirected output: no progress-bar fragments

  events = _read(workdir)
  logged = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
  assert [r["step"] for r in logged] == [2, 4, 6, 8]  # log_every 2, 8 steps
  for key in ("loss", "corr", "t", "s", "learning_rate", "steps_per_sec"):
    assert _points(events, f"train/{key}") == [
      (r["step"], pytest.approx(r[key], rel=1e-6)) for r in logged
    ]
  metrics = json.load(open(os.path.join(workdir, "eval", "metrics.json")))["metrics"]
  for column in ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"):
    assert _points(events, f"eval/{column}") == [(8, pytest.approx(metrics[column]["mean"]))]
    for name, value in metrics[column].items():
      if name != "mean" and value is not None:
        assert _points(events, f"eval/{column}/{name}") == [(8, pytest.approx(value))]
  assert [e.step for e in events.Images("train/curves")] == [8]
  assert [e.step for e in events.Images("eval/ap_curves")] == [8]
  start = metadata.parse_session_start_info_plugin_data(
    events.SummaryMetadata(metadata.SESSION_START_INFO_TAG).plugin_data.content
  )
  config = json.load(open(os.path.join(workdir, "config.json")))
  assert start.hparams["model.nside"].number_value == config["model"]["nside"]
  assert start.hparams["loss.name"].string_value == config["loss"]["name"]
