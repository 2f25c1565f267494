"""Paper-style tables, AP curves and NOCS-error summaries for NocsMetrics.

Tables are markdown strings (rows = runs or classes, APs in percent). Plots use Matplotlib's
object API on an Agg canvas, so importing this module never touches the global backend.
"""

import json
import os
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from sphere_jax.eval import nocs_metrics

PAPER_COLUMNS = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")
CORRECTED_COLUMNS = ("IoU25_corrected", "IoU50_corrected", "IoU75_corrected")

# Class means reported in the SpherePose paper (tables sota_real, sota_camera, sota_housecat).
PUBLISHED = {
  "real275": {
    "SpherePose (paper)": dict(zip(PAPER_COLUMNS[1:], (84.0, 79.0, 58.2, 67.4, 76.2, 88.2))),
    "AG-Pose (paper)": dict(zip(PAPER_COLUMNS[1:], (83.7, 79.5, 54.7, 61.7, 74.7, 83.1))),
  },
  "camera25": {
    "SpherePose (paper)": dict(zip(PAPER_COLUMNS[1:], (94.8, 92.4, 78.3, 84.3, 84.8, 92.3))),
    "AG-Pose (paper)": dict(zip(PAPER_COLUMNS[1:], (93.8, 91.3, 77.8, 82.8, 85.5, 91.6))),
  },
  "housecat6d": {
    "SpherePose (paper)": dict(
      zip(("IoU25", "IoU50") + PAPER_COLUMNS[3:], (88.8, 72.2, 19.3, 25.9, 40.9, 55.3))
    ),
    "AG-Pose (paper)": dict(
      zip(("IoU25", "IoU50") + PAPER_COLUMNS[3:], (81.8, 62.5, 11.5, 12.0, 32.7, 35.8))
    ),
  },
}
# The paper's NOCS-error table (REAL275): mean NOCS angle (deg) and distance (x100).
# The paper's NOCS-error table: REAL275 only, so these rows stand only beside a REAL275 run.
PUBLISHED_NOCS_ERRORS_DATASET = "real275"
# What the distance column means (see `nocs_errors`): the paper does not state its scale.
NOCS_DISTANCE_NOTE = (
  "Distance: mean ||pred - gt|| x 100 of the unit NOCS vectors R^T A. The paper does not state "
  "its scale (its 3.89 fits vectors of radius 0.5, not 1), so only the angle column compares "
  "like with like."
)
PUBLISHED_NOCS_ERRORS = {
  "DPDN (paper)": (16.62, 10.50),
  "AG-Pose (paper)": (10.36, 5.88),
  "SpherePose (paper)": (4.52, 3.89),
}

Run = nocs_metrics.NocsMetrics | Mapping[str, Any]
AP_CURVES_DPI = 100


def headline_means(run: Run) -> dict[str, float]:
  """Column name -> class-mean AP in percent.

  `run` is a NocsMetrics, a `nocs_metrics.to_json` dict, or a plain {column: percent} mapping
  (e.g. an entry of PUBLISHED).
  """
  if isinstance(run, nocs_metrics.NocsMetrics):
    run = nocs_metrics.to_json(run)
  if "metrics" in run:
    return {k: v["mean"] for k, v in run["metrics"].items()}
  return {k: float(v) for k, v in run.items()}


def _cell(value: float | None, digits: int) -> str:
  return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def _markdown(header: list[str], rows: list[list[str]]) -> str:
  lines = [
    "| " + " | ".join(header) + " |",
    "|" + "|".join(["---"] + [":-:"] * (len(header) - 1)) + "|",
  ]
  lines += ["| " + " | ".join(r) + " |" for r in rows]
  return "\n".join(lines) + "\n"


def paper_table(
  runs: Mapping[str, Run], columns: tuple[str, ...] = PAPER_COLUMNS, digits: int = 1
) -> str:
  """Markdown table, one row per run (class-mean AP, percent); '-' where a run lacks a column."""
  rows = []
  for name, run in runs.items():
    means = headline_means(run)
    rows.append([name] + [_cell(means.get(c), digits) for c in columns])
  return _markdown(["Method", *columns], rows)


def category_table(
  metrics: nocs_metrics.NocsMetrics,
  columns: tuple[str, ...] = PAPER_COLUMNS + CORRECTED_COLUMNS,
  digits: int = 1,
) -> str:
  """Markdown table, one row per class plus "mean", AP in percent (the paper's category tables)."""
  headline = metrics.headline()
  columns = tuple(c for c in columns if c in headline)
  rows = [
    [name] + [_cell(headline[c][name], digits) for c in columns]
    for name in metrics.class_names + ("mean",)
  ]
  return _markdown(["Category", *columns], rows)


def plot_ap_curves(metrics: nocs_metrics.NocsMetrics, path: str, title: str | None = None) -> str:
  """Writes a PNG with AP vs 3D IoU (headline and corrected), rotation and translation.

  Rotation curves are taken at the 100 cm sentinel and translation curves at the 360 degree
  sentinel, as VI-Net's `plot_mAP` draws them. Returns `path`.
  """
  fig = ap_curves_figure(metrics, title)
  fig.savefig(path, dpi=AP_CURVES_DPI)
  return path


def ap_curves_figure(metrics: nocs_metrics.NocsMetrics, title: str | None = None) -> Figure:
  """The figure of `plot_ap_curves`: one panel per error kind, one curve per class + mean."""
  m = metrics
  panels = [
    ("3D IoU (NOCS)", "3D IoU threshold (%)", 100 * m.iou_thresholds, m.iou_ap),
    ("3D IoU (corrected)", "3D IoU threshold (%)", 100 * m.iou_thresholds, m.iou_ap_corrected),
    ("Rotation", "rotation error threshold (degrees)", m.degree_thresholds[:-1],
     m.pose_ap[:, :-1, -1]),
    ("Translation", "translation error threshold (cm)", m.shift_thresholds[:-1],
     m.pose_ap[:, -1, :-1]),
  ]  # fmt: skip
  fig = Figure(figsize=(13, 3.5))
  FigureCanvasAgg(fig)
  axes = fig.subplots(1, len(panels), sharey=True)
  for ax, (name, xlabel, x, ap) in zip(axes, panels):
    for cls, curve in zip(m.class_names, ap):
      if np.all(np.isfinite(curve)):
        ax.plot(x, 100 * curve, label=cls, linewidth=1)
    ax.plot(x, 100 * m.class_mean(ap), "k--", label="mean", linewidth=1.5)
    ax.set(title=name, xlabel=xlabel, xlim=(x[0], x[-1]), ylim=(0, 100))
    ax.grid(alpha=0.3)
  axes[0].set_ylabel("Average precision (%)")
  axes[-1].legend(loc="lower right", fontsize="small")
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  return fig


class NocsErrors(NamedTuple):
  """Per-instance mean NOCS errors (the paper's NOCS-error table). K instances."""

  angle_deg: np.ndarray  # (K,) mean angle between predicted and GT NOCS vectors, degrees
  distance_cm: np.ndarray  # (K,) mean ||pred - gt|| x 100, in NOCS units (nominal "cm")

  def mean(self) -> tuple[float, float]:
    """(mean angle in degrees, mean distance x 100) over instances."""
    return float(np.mean(self.angle_deg)), float(np.mean(self.distance_cm))


def nocs_errors(
  pred_nocs: np.ndarray, gt_nocs: np.ndarray, mask: np.ndarray | None = None
) -> NocsErrors:
  """Mean NOCS angle and distance errors of each instance.

  "Angle" is the angle between the predicted and GT NOCS coordinates as vectors from the NOCS
  origin; "distance (cm)" is their Euclidean distance x 100. NOCS is normalised (object
  diagonal 1), so these "cm" are hundredths of a NOCS unit, not metric centimetres.
  For SpherePose's spherical NOCS (unit vectors R^T A) the paper's 4.52 deg / 3.89 cannot come
  from unit vectors: a chord is at least 2/pi of its arc, so unit vectors would give >= 5.0.
  It fits vectors of radius 0.5 (the NOCS cube's half side: chord ~ 0.5 x 0.0789 rad x 100 =
  3.9) [UNVERIFIED]; pass 0.5 * unit vectors to compare with the paper.

  Args:
    pred_nocs: (K, M, 3) predicted NOCS (points or anchors) of K instances.
    gt_nocs: (K, M, 3) ground truth.
    mask: optional (K, M) bool: which entries count (e.g. observed anchors); every instance
      needs at least one.

  Returns:
    NocsErrors with (K,) per-instance means (instances weigh equally in NocsErrors.mean).
  """
  pred, gt = np.asarray(pred_nocs, np.float64), np.asarray(gt_nocs, np.float64)
  if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
    raise ValueError(f"pred_nocs {pred.shape} and gt_nocs {gt.shape} must both be (K, M, 3)")
  mask = np.ones(pred.shape[:2], bool) if mask is None else np.asarray(mask, bool)
  if mask.shape != pred.shape[:2] or not np.all(mask.any(axis=1)):
    raise ValueError(f"mask {mask.shape} must be (K, M) = {pred.shape[:2]}, >= 1 entry per row")
  norms = np.linalg.norm(pred, axis=-1) * np.linalg.norm(gt, axis=-1)
  if np.any(norms[mask] == 0):
    raise ValueError("a NOCS vector at the origin has no angle; mask it out")
  cos = np.clip(np.sum(pred * gt, axis=-1) / np.where(norms == 0, 1, norms), -1.0, 1.0)
  angle = np.degrees(np.arccos(cos))
  dist = 100 * np.linalg.norm(pred - gt, axis=-1)
  count = mask.sum(axis=1)
  return NocsErrors(
    np.where(mask, angle, 0).sum(axis=1) / count, np.where(mask, dist, 0).sum(axis=1) / count
  )


def nocs_error_table(rows: Mapping[str, NocsErrors | tuple[float, float]], digits: int = 2) -> str:
  """Markdown version of the paper's NOCS-error table (mean NOCS angle and distance)."""
  body = []
  for name, value in rows.items():
    angle, dist = value.mean() if isinstance(value, NocsErrors) else value
    body.append([name, _cell(angle, digits), _cell(dist, digits)])
  return _markdown(["Method", "Angle (deg)", "Distance (x100)"], body)


def tensorboard_scalars(
  metrics: nocs_metrics.NocsMetrics, columns: tuple[str, ...] = PAPER_COLUMNS + CORRECTED_COLUMNS
) -> dict[str, float]:
  """The headline APs in percent as TensorBoard scalars: {"IoU50": class mean, "IoU50/mug": the
  class's, ...}; a class without ground truth (AP NaN, left out of the mean) is left out."""
  headline = metrics.headline()
  out = {}
  for column in (c for c in columns if c in headline):
    out[column] = headline[column]["mean"]
    out |= {f"{column}/{name}": headline[column][name] for name in metrics.class_names}
  return {k: v for k, v in out.items() if np.isfinite(v)}


def write_tensorboard(
  metrics: nocs_metrics.NocsMetrics,
  logdir: str,
  step: int,
  prefix: str,
  *,
  nocs_error: NocsErrors | None = None,
  title: str | None = None,
) -> str:
  """Appends an evaluation to `logdir`'s TensorBoard run at checkpoint `step`: the scalars of
  `tensorboard_scalars` (+ the mean NOCS angle error) as `<prefix>/<name>` and the AP curves as
  the image `<prefix>/ap_curves` (sphere_jax/io/tensorboard_events.py). Returns the event file."""
  from sphere_jax.io import tensorboard_events

  scalars = tensorboard_scalars(metrics)
  if nocs_error is not None:
    scalars["nocs_angle_deg"] = nocs_error.mean()[0]
  writer = tensorboard_events.EventWriter(logdir)
  try:
    writer.scalars(step, scalars, prefix=prefix)
    writer.figure(f"{prefix}/ap_curves", ap_curves_figure(metrics, title), step, dpi=AP_CURVES_DPI)
  finally:
    writer.close()
  return writer.path


MASKS = ("gt", "mrcnn")  # the detections a run was evaluated on


def masked_name(name: str, masks: str) -> str:
  """The row name of a run: a ground-truth-mask run says so ("... (GT masks)").

  The paper's REAL275 / CAMERA25 rows use Mask R-CNN detections (paper §4.1); a GT-mask row
  beside them without the label would compare easier inputs as if they were the same.
  """
  if masks not in MASKS:
    raise ValueError(f"masks={masks!r}: choose one of {MASKS}")
  if masks == "gt" and "GT masks" not in name:
    return f"{name} (GT masks)"
  return name


class ReportFiles(NamedTuple):
  """Paths written by write_report."""

  metrics_json: str
  table: str
  category_table: str
  curves: str
  nocs_errors: str | None


def write_report(
  metrics: nocs_metrics.NocsMetrics,
  out_dir: str,
  *,
  name: str = "ours",
  masks: str | None = None,
  baselines: Mapping[str, Run] | None = None,
  nocs_error: NocsErrors | None = None,
  dataset: str | None = None,
  columns: tuple[str, ...] = PAPER_COLUMNS,
  verbose: bool = True,
) -> ReportFiles:
  """Writes metrics.json, table.md, table_per_category.md, ap_curves.png (+ nocs_errors.md).

  Args:
    metrics: the run to report.
    out_dir: created if needed.
    name: the run's row name in table.md (and the other tables and the plot title).
    masks: the detections the run was evaluated on, 'gt' or 'mrcnn'; 'gt' appends
      "(GT masks)" to `name` (`masked_name`). Required with `baselines`: published rows are
      never tabled beside a run whose masks are not stated.
    baselines: extra rows for table.md, e.g. PUBLISHED["real275"].
    nocs_error: optional NOCS errors of the run, tabled beside PUBLISHED_NOCS_ERRORS when
      `dataset` is REAL275 (the paper's table), alone otherwise.
    dataset: the run's dataset name (config.data.name).
    columns: table.md columns.
    verbose: print table.md and the per-category table.
  """
  if masks is not None:
    name = masked_name(name, masks)
  elif baselines:
    raise ValueError(
      "write_report: pass masks='gt' or 'mrcnn' with baselines, so a ground-truth-mask run "
      "is labelled beside the published rows"
    )
  os.makedirs(out_dir, exist_ok=True)
  paths = {
    k: os.path.join(out_dir, f)
    for k, f in (
      ("json", "metrics.json"),
      ("table", "table.md"),
      ("cat", "table_per_category.md"),
      ("png", "ap_curves.png"),
    )
  }
  with open(paths["json"], "w") as f:
    json.dump(nocs_metrics.to_json(metrics), f, indent=1, allow_nan=False)
  table = paper_table({name: metrics, **(baselines or {})}, columns)
  per_category = category_table(metrics)
  with open(paths["table"], "w") as f:
    f.write(table)
  with open(paths["cat"], "w") as f:
    f.write(per_category)
  plot_ap_curves(metrics, paths["png"], title=name)
  errors_path = None
  if nocs_error is not None:
    errors_path = os.path.join(out_dir, "nocs_errors.md")
    with open(errors_path, "w") as f:
      published = PUBLISHED_NOCS_ERRORS if dataset == PUBLISHED_NOCS_ERRORS_DATASET else {}
      f.write(nocs_error_table({name: nocs_error, **published}) + "\n" + NOCS_DISTANCE_NOTE + "\n")
  if verbose:
    print(table)
    print(per_category)
  return ReportFiles(paths["json"], paths["table"], paths["cat"], paths["png"], errors_path)
