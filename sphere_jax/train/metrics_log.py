"""Training metrics on disk: `metrics.jsonl`, TensorBoard events, and curves.png.

The JSONL file is appended and flushed per line, so a crash loses nothing already logged; on
resume, lines beyond the resumed step are dropped so the log matches the run it describes.
With `tensorboard=True` (config.train.tensorboard, on by default) the same scalars go to
the workdir's TensorBoard run as train/<name>, with the config as hyperparameters and the
curves as the image train/curves (`tensorboard --logdir WORKDIR`; sphere_jax/io/
tensorboard_events.py, which also purges a resumed run's dropped points from TensorBoard).
"""

import json
import math
import os

import numpy as np
from matplotlib import ticker
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from sphere_jax.io import atomic_write, tensorboard_events

# What each logged scalar is, for the plot: (panel title, y-axis label with its unit).
# The loss terms are those of train/step.py `compute_losses`.
METRIC_LABELS = {
  "loss": ("Total loss", "weighted sum of the terms (unitless)"),
  "corr": ("Correspondence loss", "per-anchor NOCS loss (unitless)"),
  "t": ("Translation loss", "mean |t error| per axis (m)"),
  "s": ("Size loss", "mean |size error| per axis (m)"),
  "nocs_angle_deg": ("NOCS angle error", "mean angle (degrees)"),
  "grad_norm": ("Gradient norm", "global L2 norm (unitless)"),
  "learning_rate": ("Learning rate", "Adam step size (warm-up cosine)"),
  "steps_per_sec": ("Training speed", "steps / s"),
}
LOG_SCALE_KEYS = ("loss", "corr", "t", "s")
# A log y axis only where the curve spans more than this factor: over less, log ticks are
# all minor ones and read worse than a linear axis.
LOG_SCALE_MIN_RANGE = 10.0
PLOT_DPI = 80
CURVES_TAG = f"{tensorboard_events.TRAIN}/curves"


class MetricsLog:
  """metrics.jsonl (+ TensorBoard events) of one training run in `workdir`.

  Args:
    workdir: the run's folder (created if needed).
    resume_step: the step a resumed run starts from (None: a fresh run, the log restarts).
    enabled: False writes nothing (the non-lead processes of a multi-host run).
    tensorboard: also write the workdir's TensorBoard events.
    hyperparameters: the run's config, written once as TensorBoard hyperparameters.
  """

  def __init__(
    self,
    workdir: str,
    *,
    resume_step: int | None = None,
    enabled: bool = True,
    tensorboard: bool = False,
    hyperparameters=None,
  ):
    self.path = os.path.join(workdir, "metrics.jsonl")
    self.plot_path = os.path.join(workdir, "curves.png")
    self.enabled = enabled
    self.events = None
    if not enabled:
      return
    os.makedirs(workdir, exist_ok=True)
    if resume_step is None:
      open(self.path, "w").close()
    elif os.path.exists(self.path):
      kept = [r for r in self.read() if r["step"] <= resume_step]
      with open(self.path, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in kept)
    if tensorboard:
      self.events = tensorboard_events.EventWriter(workdir, resume_step=resume_step)
      if hyperparameters is not None:
        self.events.hyperparameters(hyperparameters)

  def write(self, step: int, metrics: dict) -> None:
    if not self.enabled:
      return
    record = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
    try:
      with open(self.path, "a") as f:
        f.write(json.dumps(record) + "\n")
    except OSError as e:  # a full disk's ENOSPC names no file by itself
      raise atomic_write.named(e, self.path) from e
    if self.events is not None:
      values = {k: v for k, v in record.items() if k != "step"}
      self.events.scalars(record["step"], values, prefix=tensorboard_events.TRAIN)

  def read(self) -> list[dict]:
    if not os.path.exists(self.path):
      return []
    with open(self.path) as f:
      return [json.loads(line) for line in f if line.strip()]

  def close(self) -> None:
    if self.events is not None:
      self.events.close()
      self.events = None

  def plot(self) -> None:
    """Plots every logged metric against the step into curves.png (one panel per metric), and
    into TensorBoard (the image train/curves at the last logged step) while events are open."""
    records = self.read()
    if not self.enabled or not records:
      return
    run = os.path.basename(os.path.abspath(os.path.dirname(self.path)))
    fig = plot_curves(records, title=f"Training curves of {run} (metrics.jsonl)")
    tmp = self.plot_path + ".tmp.png"
    fig.savefig(tmp, dpi=PLOT_DPI)
    os.replace(tmp, self.plot_path)
    if self.events is not None:
      self.events.figure(CURVES_TAG, fig, records[-1]["step"], dpi=PLOT_DPI)


def plot_curves(records: list[dict], title: str | None = None) -> Figure:
  """A figure with one panel per metric of `records` (metrics.jsonl lines) against the step.

  Panels are titled and y-labelled from METRIC_LABELS (unknown keys by their name); tick
  labels are plain numbers (no offset, no "x 10^0"), the steps with thousands separators.
  """
  logged = dict.fromkeys(k for r in records for k in r if k != "step")
  keys = [k for k in METRIC_LABELS if k in logged] + [k for k in logged if k not in METRIC_LABELS]
  cols = min(3, len(keys))
  rows = -(-len(keys) // cols)
  fig = Figure(figsize=(4.2 * cols, 3.1 * rows + 0.5))
  FigureCanvasAgg(fig)
  axes = fig.subplots(rows, cols, squeeze=False)
  for ax, key in zip(axes.flat, keys):
    points = [(r["step"], r[key]) for r in records if key in r and math.isfinite(r[key])]
    steps, values = [p[0] for p in points], [p[1] for p in points]
    ax.plot(steps, values, marker="." if len(points) < 30 else None)
    name, unit = METRIC_LABELS.get(key, (key, key))
    ax.set_title(name, fontsize="medium")
    ax.set_ylabel(unit)
    ax.set_xlabel("training step")
    ax.grid(alpha=0.3)
    positive = bool(values) and min(values) > 0
    if key in LOG_SCALE_KEYS and positive and max(values) / min(values) > LOG_SCALE_MIN_RANGE:
      ax.set_yscale("log")
      ax.yaxis.set_minor_formatter(ticker.FuncFormatter(_minor_log_label))
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: tick_label(v)))
    ax.xaxis.set_major_locator(ticker.MaxNLocator(nbins=5, integer=True))
    ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:,.0f}"))
  for ax in list(axes.flat)[len(keys) :]:
    ax.axis("off")
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  return fig


def tick_label(value: float) -> str:
  """A plain tick label: 0.25, 1.5, 0.000075, 200000 (e-notation below 1e-6 or from 1e9).

  Six significant digits at most, so float noise (0.30000000000000004) reads 0.3.
  """
  if value == 0 or not math.isfinite(value):
    return "0" if value == 0 else str(value)
  if 1e-6 <= abs(value) < 1e9:
    return np.format_float_positional(value, precision=6, unique=True, fractional=False, trim="-")
  return f"{value:.2g}"


def _minor_log_label(value: float, _) -> str:
  """Labels the 2x and 5x minor ticks of a log axis (0.2, 0.5, 2, 5...), plainly."""
  if value <= 0:
    return ""
  mantissa = value / 10 ** math.floor(math.log10(value) + 1e-9)
  return tick_label(value) if round(mantissa, 6) in (2.0, 5.0) else ""
