"""Tests for sphere_jax.eval.report: tables carry the numbers, PNGs are valid, NOCS errors."""

import json
import math

import cv2
import numpy as np
import pytest

from sphere_jax.eval import nocs_metrics as nm
from sphere_jax.eval import report

CLASSES = nm.PROTOCOLS["nocs"].class_names


def _result(cid, gt_t, pred_t, score=0.9):
  rt = lambda t: np.array([[0.1, 0, 0, t[0]], [0, 0.1, 0, t[1]], [0, 0, 0.1, t[2]], [0, 0, 0, 1]])
  return {
    "gt_class_ids": np.array([cid]),
    "gt_RTs": rt(gt_t)[None],
    "gt_scales": np.ones((1, 3)),
    "gt_handle_visibility": np.ones(1),
    "pred_class_ids": np.array([cid]),
    "pred_RTs": rt(pred_t)[None],
    "pred_scales": np.ones((1, 3)),
    "pred_scores": np.array([score]),
  }


@pytest.fixture(scope="module")
def metrics():
  # One exact prediction per class, plus a laptop 3 cm off: laptop 5deg2cm = 0, 5deg5cm = 50.
  results = [_result(c, (0.1 * c, 0, 1.0), (0.1 * c, 0, 1.0)) for c in range(1, 7)]
  results.append(_result(5, (0.0, 0.2, 1.0), (0.03, 0.2, 1.0), score=0.5))
  return nm.compute_metrics(results, CLASSES, nm.PROTOCOLS["nocs"].symmetric_names)


def test_paper_table_contains_numbers(metrics):
  h = metrics.headline()
  assert h["5deg2cm"]["laptop"] == 50.0 and h["5deg5cm"]["laptop"] == 100.0
  table = report.paper_table({"ours": metrics, **report.PUBLISHED["real275"]})
  lines = table.splitlines()
  assert lines[0] == "| Method | " + " | ".join(report.PAPER_COLUMNS) + " |"
  ours = lines[2].split(" | ")
  assert ours[0] == "| ours" and ours[4] == f"{h['5deg2cm']['mean']:.1f}"  # 550 / 6 = 91.7
  assert ours[4] == "91.7" and ours[5] == "100.0"
  assert "| SpherePose (paper) | - | 84.0 | 79.0 | 58.2 | 67.4 | 76.2 | 88.2 |" in table


def test_category_table_rows(metrics):
  table = report.category_table(metrics)
  rows = {line.split(" | ")[0].lstrip("| "): line for line in table.splitlines()[2:]}
  assert set(rows) == set(CLASSES) | {"mean"}
  assert rows["laptop"].split(" | ")[4] == "50.0"  # columns: IoU25 IoU50 IoU75 5deg2cm ...
  assert "IoU50_corrected" in table.splitlines()[0]


def _is_png(path):
  with open(path, "rb") as f:
    head = f.read(8)
  image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  return head == b"\x89PNG\r\n\x1a\n" and image is not None and image.shape[0] > 100


def test_write_report_files(metrics, tmp_path, capsys):
  errs = report.NocsErrors(np.array([4.0, 6.0]), np.array([3.0, 5.0]))
  files = report.write_report(
    metrics,
    str(tmp_path),
    name="run1",
    masks="mrcnn",
    baselines=report.PUBLISHED["real275"],
    nocs_error=errs,
  )
  assert _is_png(files.curves)
  with open(files.metrics_json) as f:
    js = json.load(f)
  assert js["metrics"]["5deg2cm"]["laptop"] == 50.0
  assert len(js["curves"]["iou"]["ap"]["mean"]) == 101
  assert "| run1 |" in open(files.table).read() and "| mug |" in open(files.category_table).read()
  assert "| run1 | 5.00 | 4.00 |" in open(files.nocs_errors).read()
  assert "| run1 |" in capsys.readouterr().out


def test_gt_mask_run_is_labelled_in_every_table(metrics, tmp_path, capsys):
  errs = report.NocsErrors(np.array([4.0]), np.array([3.0]))
  files = report.write_report(
    metrics,
    str(tmp_path),
    name="sphere-jax (real275)",
    masks="gt",
    baselines=report.PUBLISHED["real275"],
    nocs_error=errs,
  )
  rows = [line for line in open(files.table).read().splitlines() if "sphere-jax" in line]
  assert rows and all("sphere-jax (real275) (GT masks) |" in r for r in rows)
  assert "| sphere-jax (real275) (GT masks) |" in open(files.nocs_errors).read()
  out = capsys.readouterr().out
  assert "SpherePose (paper)" in out and "| sphere-jax (real275) |" not in out
  assert report.masked_name("x (GT masks)", "gt") == "x (GT masks)"  # said once
  assert report.masked_name("x", "mrcnn") == "x"


def test_published_rows_need_the_masks_stated(metrics, tmp_path):
  with pytest.raises(ValueError, match="masks='gt' or 'mrcnn'"):
    report.write_report(metrics, str(tmp_path), baselines=report.PUBLISHED["real275"])
  with pytest.raises(ValueError, match="'maskrcnn'"):
    report.write_report(metrics, str(tmp_path), masks="maskrcnn")
  report.write_report(metrics, str(tmp_path), verbose=False)  # no published rows: no label


def test_nocs_errors_hand_computed():
  # Instance 0: unit x vs unit y (90 deg, distance sqrt 2); instance 1: exact and a masked miss.
  pred = np.array([[[1.0, 0, 0], [0, 0, 1.0]], [[0, 0, 1.0], [1.0, 0, 0]]])
  gt = np.array([[[0, 1.0, 0], [0, 0, 1.0]], [[0, 0, 1.0], [-1.0, 0, 0]]])
  e = report.nocs_errors(pred, gt, mask=np.array([[True, True], [True, False]]))
  np.testing.assert_allclose(e.angle_deg, [45.0, 0.0], atol=1e-12)
  np.testing.assert_allclose(e.distance_cm, [50 * math.sqrt(2), 0.0], atol=1e-12)
  assert e.mean() == pytest.approx((22.5, 25 * math.sqrt(2)))
  with pytest.raises(ValueError, match="origin"):
    report.nocs_errors(np.zeros((1, 1, 3)), np.ones((1, 1, 3)))
  assert "| DPDN (paper) | 16.62 | 10.50 |" in report.nocs_error_table(report.PUBLISHED_NOCS_ERRORS)


def test_nocs_error_table_shows_the_paper_rows_beside_real275_runs_only(metrics, tmp_path):
  errs = report.NocsErrors(np.array([4.0]), np.array([3.0]))
  for dataset, paper_rows in (("synthetic", False), ("real275", True), (None, False)):
    files = report.write_report(
      metrics, str(tmp_path / str(dataset)), name="run", masks="gt", nocs_error=errs,
      dataset=dataset, verbose=False,
    )  # fmt: skip
    text = open(files.nocs_errors).read()
    assert "| run (GT masks) | 4.00 | 3.00 |" in text
    assert ("SpherePose (paper)" in text) == paper_rows and ("DPDN (paper)" in text) == paper_rows
    assert "does not state its scale" in text  # the distance column's scale is said plainly



def test_ap_curves_name_every_axis_with_its_unit(metrics):
  fig = report.ap_curves_figure(metrics, title="run1")
  fig.canvas.draw()
  assert [ax.get_xlabel() for ax in fig.axes] == [
    "3D IoU threshold (%)",
    "3D IoU threshold (%)",
    "rotation error threshold (degrees)",
    "translation error threshold (cm)",
  ]
  assert fig.axes[0].get_ylabel() == "Average precision (%)" and fig.get_suptitle() == "run1"
  assert [t.get_text() for t in fig.axes[-1].get_legend().get_texts()][-1] == "mean"
  for ax in fig.axes:  # plain tick labels: no offset or scientific multiplier
    assert ax.xaxis.get_offset_text().get_text() == ax.yaxis.get_offset_text().get_text() == ""


def test_evaluation_scalars_and_curves_go_to_tensorboard_at_the_step(metrics, tmp_path):
  from tensorboard.backend.event_processing.event_accumulator import IMAGES, EventAccumulator

  errs = report.NocsErrors(np.array([4.0, 6.0]), np.array([3.0, 5.0]))
  report.write_tensorboard(metrics, str(tmp_path), 7, "eval_real", nocs_error=errs, title="x")
  events = EventAccumulator(str(tmp_path), size_guidance={IMAGES: 0})
  events.Reload()
  value = lambda tag: [(e.step, e.value) for e in events.Scalars(tag)]
  # The fixture's hand-known APs (see `metrics`): laptop 5deg2cm 50, every other class 100.
  assert value("eval_real/5deg2cm/laptop") == [(7, 50.0)]
  assert value("eval_real/5deg2cm/mug") == [(7, 100.0)]
  assert value("eval_real/5deg2cm") == [(7, pytest.approx(550 / 6, rel=1e-7))]
  assert value("eval_real/5deg5cm") == [(7, 100.0)]
  assert value("eval_real/nocs_angle_deg") == [(7, 5.0)]  # the instances' mean angle
  tags = set(events.Tags()["scalars"])
  columns = report.PAPER_COLUMNS + report.CORRECTED_COLUMNS
  assert tags == {f"eval_real/{c}" for c in columns} | {
    f"eval_real/{c}/{name}" for c in columns for name in CLASSES
  } | {"eval_real/nocs_angle_deg"}
  assert [e.step for e in events.Images("eval_real/ap_curves")] == [7]


def test_tensorboard_scalars_leave_out_a_class_without_ground_truth():
  results = [_result(c, (0.1 * c, 0, 1.0), (0.1 * c, 0, 1.0)) for c in (1, 2)]
  with pytest.warns(UserWarning, match="no GT instance"):
    partial = nm.compute_metrics(results, CLASSES, ())
  scalars = report.tensorboard_scalars(partial, ("IoU50",))
  assert scalars == {"IoU50": 100.0, f"IoU50/{CLASSES[0]}": 100.0, f"IoU50/{CLASSES[1]}": 100.0}
