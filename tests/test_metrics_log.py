"""Tests of sphere_jax/train/metrics_log.py: metrics.jsonl, TensorBoard events, curves.png."""

import json

import cv2
import pytest
from tensorboard.backend.event_processing.event_accumulator import IMAGES, EventAccumulator
from tensorboard.plugins.hparams import metadata as hparams_metadata

from sphere_jax.train import metrics_log


def _records(steps, **series):
  return [{"step": s, **{k: v[i] for k, v in series.items()}} for i, s in enumerate(steps)]


def _tick_texts(axis):
  return [t.get_text() for t in axis.get_ticklabels() if t.get_text()]


def test_curves_have_titles_units_and_plain_ticks():
  # Values and steps where matplotlib's default formatter would add an offset ("+1.45") or
  # "1e5" to the axis instead of plain tick labels.
  steps = [100_000, 100_020, 100_040, 100_060]
  records = _records(
    steps,
    loss=[1.4522, 1.4519, 1.4511, 1.4503],
    t=[0.0302, 0.0301, 0.0300, 0.0299],
    learning_rate=[1.5e-4, 1.1e-4, 5e-5, 1e-6],
    custom=[1.0, 2.0, 3.0, 4.0],
  )
  fig = metrics_log.plot_curves(records, title="Training curves of run")
  fig.canvas.draw()
  axes = [ax for ax in fig.axes if ax.axison]
  assert [ax.get_title() for ax in axes] == [
    "Total loss", "Translation loss", "Learning rate", "custom",
  ]  # fmt: skip
  assert axes[1].get_ylabel() == "mean |t error| per axis (m)"
  assert all(ax.get_xlabel() == "training step" for ax in axes)
  assert fig.get_suptitle() == "Training curves of run"
  for ax in axes:
    assert ax.get_yscale() == "linear"  # less than a decade: no log axis
    assert ax.yaxis.get_offset_text().get_text() == ""
    assert ax.xaxis.get_offset_text().get_text() == ""
    labels = _tick_texts(ax.yaxis) + _tick_texts(ax.xaxis)
    assert labels and not any("e" in x or "\u00d7" in x or "$" in x for x in labels), labels
  assert "100,000" in _tick_texts(axes[0].xaxis)  # steps with a thousands separator
  assert any(x.startswith("0.0000") for x in _tick_texts(axes[2].yaxis))  # 0.00005, plainly


def test_a_loss_over_decades_gets_a_log_axis_with_plain_labels():
  records = _records(range(0, 500, 100), loss=[100.0, 10.0, 1.0, 0.2, 0.05])
  fig = metrics_log.plot_curves(records)
  fig.canvas.draw()
  (ax,) = fig.axes
  assert ax.get_yscale() == "log"
  majors = _tick_texts(ax.yaxis)
  assert {"0.1", "1", "10", "100"} <= set(majors), majors
  minors = [t.get_text() for t in ax.yaxis.get_minorticklabels() if t.get_text()]
  assert {"0.2", "0.5", "2", "5"} <= set(minors) and "0.3" not in minors


def test_tick_label():
  got = [metrics_log.tick_label(v) for v in (0.30000000000000004, 2e5, 7.5e-5, 4e-7, 0.0)]
  assert got == ["0.3", "200000", "0.000075", "4e-07", "0"]


def _events(workdir):
  accumulator = EventAccumulator(str(workdir), size_guidance={IMAGES: 0})
  accumulator.Reload()
  return accumulator


def test_tensorboard_events_beside_metrics_jsonl_and_a_resume(tmp_path):
  config = {"loss": {"name": "l2"}, "train": {"num_steps": 30}}
  log = metrics_log.MetricsLog(str(tmp_path), tensorboard=True, hyperparameters=config)
  for step in (10, 20, 30):
    log.write(step, {"loss": 1.0 / step, "t": 0.25})
  log.plot()
  log.close()
  events = _events(tmp_path)
  assert sorted(events.Tags()["scalars"]) == ["train/loss", "train/t"]
  assert [(e.step, e.value) for e in events.Scalars("train/loss")] == [
    (s, pytest.approx(1.0 / s, rel=1e-7)) for s in (10, 20, 30)
  ]
  assert [e.step for e in events.Images(metrics_log.CURVES_TAG)] == [30]  # at the last step
  (image,) = events.Images(metrics_log.CURVES_TAG)
  png = cv2.imread(str(tmp_path / "curves.png"))
  assert (image.height, image.width) == png.shape[:2]  # the figure of curves.png, same size
  start = events.SummaryMetadata(hparams_metadata.SESSION_START_INFO_TAG).plugin_data.content
  hparams = hparams_metadata.parse_session_start_info_plugin_data(start).hparams
  assert hparams["loss.name"].string_value == "l2" and hparams["train.num_steps"].number_value == 30

  resumed = metrics_log.MetricsLog(str(tmp_path), resume_step=20, tensorboard=True)
  resumed.write(30, {"loss": 0.5, "t": 0.2})
  resumed.close()
  assert [r["step"] for r in resumed.read()] == [10, 20, 30]
  assert resumed.read()[-1]["loss"] == pytest.approx(0.5)
  assert json.loads((tmp_path / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 30
  # TensorBoard shows what metrics.jsonl holds: the first run's 30 (and its plot) purged.
  events = _events(tmp_path)
  assert [(e.step, e.value) for e in events.Scalars("train/loss")] == [
    (10, pytest.approx(0.1)), (20, pytest.approx(0.05)), (30, 0.5),
  ]  # fmt: skip
  assert events.Images(metrics_log.CURVES_TAG) == []


def test_no_event_file_unless_asked(tmp_path):
  log = metrics_log.MetricsLog(str(tmp_path))
  log.write(1, {"loss": 1.0})
  log.close()
  assert not list(tmp_path.glob("events.out.tfevents.*"))
