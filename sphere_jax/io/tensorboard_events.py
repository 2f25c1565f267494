"""A workdir's TensorBoard events, written with tensorboardX: scalars, hyperparameters, images.

A training workdir is one TensorBoard run (`tensorboard --logdir workdirs` lists one run per
workdir). Into it go, under these tag prefixes (TensorBoard groups its charts by them):

  train/...       the scalars of metrics.jsonl at every logged step (train/loop.py), and
                  train/curves, the curves.png figure, when training ends
  eval/...        `evaluate.py --workdir`: the NOCS APs in percent at the evaluated checkpoint's
                  step, class means as eval/IoU50 and each class as eval/IoU50/mug, plus
                  eval/ap_curves (ap_curves.png); an evaluation written elsewhere (`--out DIR`,
                  a study's other test set) goes under eval_<DIR's name>/ instead
  hyperparameters the resolved config, flattened (`model.nside`), as the hparams plugin's
                  session start info: TensorBoard's HPARAMS tab shows every workdir's config
                  beside the last value of each of its scalars

The hyperparameters are written without an experiment summary, so TensorBoard builds the HPARAMS
table from all runs' configs together (tensorboard/plugins/hparams/backend_context.py,
`_compute_experiment_from_runs`) and no extra run folder is created (tensorboardX's own
`add_hparams` writes into a new sub-run per call).

Resuming: a run resumed from step N opens its writer with tensorboardX's `purge_step=N + 1`,
which writes a SessionLog START at N + 1; TensorBoard's reader then drops the earlier points at
steps > N (its orphaned-data purge, tensorboard/backend/event_processing/event_accumulator.py),
as the resume's metrics.jsonl drops its lines past N.

Events reach the disk within FLUSH_SECS (tensorboardX writes from a background thread);
metrics.jsonl, flushed per line, stays the record that a kill never shortens.
"""

import glob
import os
import re
import time
from collections.abc import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

TRAIN = "train"
EVAL = "eval"
FLUSH_SECS = 5
# What the event file names end with (after tensorboardX's `.<seconds>.<host>`): the clock in
# nanoseconds and the process id. tensorboardX opens its file with "wb", so two writers of one
# workdir in the same second (a resume right after a stop) would otherwise share a name and the
# second would erase the first; TensorBoard reads a folder's event files in name order, which
# the nanoseconds keep chronological within a second.
_SUFFIX = ".{ns:019d}.{pid}"


class EventWriter:
  """Appends events to `logdir`'s TensorBoard run (one new event file per writer).

  Args:
    logdir: created if needed (the training workdir).
    resume_step: the step a resumed run starts from: points an earlier run logged after it are
      purged from TensorBoard's view (a SessionLog START at resume_step + 1).
  """

  def __init__(self, logdir: str, *, resume_step: int | None = None):
    from tensorboardX import SummaryWriter  # 0.5-0.8 s of imports: only where events are written

    os.makedirs(logdir, exist_ok=True)
    self.logdir = logdir
    suffix = _SUFFIX.format(ns=time.time_ns(), pid=os.getpid())
    self._writer = SummaryWriter(
      logdir,
      purge_step=None if resume_step is None else int(resume_step) + 1,
      flush_secs=FLUSH_SECS,
      filename_suffix=suffix,
    )
    (self.path,) = glob.glob(os.path.join(glob.escape(logdir), f"events.out.tfevents.*{suffix}"))

  def scalars(self, step: int, values: Mapping[str, float], prefix: str) -> None:
    """One scalar per entry, tagged `<prefix>/<name>`, at `step` (non-finite values kept: a
    NaN loss is worth seeing)."""
    for name, value in values.items():
      self._writer.add_scalar(f"{prefix}/{name}", float(value), int(step))

  def figure(self, tag: str, figure: Figure, step: int, dpi: float = 80) -> None:
    """The Matplotlib figure as an image (PNG in the event), drawn on its own Agg canvas."""
    self._writer.add_image(tag, figure_pixels(figure, dpi), int(step), dataformats="HWC")

  def hyperparameters(self, config) -> None:
    """The config (a ConfigDict or nested dict) flattened, as the hparams plugin reads it."""
    from tensorboardX.summary import hparams

    _, session_start, _ = hparams(flat_hparams(config), {})
    self._writer.file_writer.add_summary(session_start, 0)

  def flush(self) -> None:
    self._writer.flush()

  def close(self) -> None:
    self._writer.close()


def figure_pixels(figure: Figure, dpi: float = 80) -> np.ndarray:
  """(H, W, 3) uint8 RGB of `figure` rendered at `dpi` (the global pyplot state untouched)."""
  canvas = FigureCanvasAgg(figure)
  figure.set_dpi(dpi)
  canvas.draw()
  return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def flat_hparams(config, prefix: str = "") -> dict[str, str | float | bool]:
  """{"model.nside": 4, "loss.name": "hyperbolic_l2", "augment.scale": "(0.8, 1.2)", ...}.

  The hparams plugin stores numbers, strings and booleans; a tuple or list becomes its text and
  None the string "None", so every field of the config has a column.
  """
  items = config.items() if hasattr(config, "items") else ()
  out = {}
  for key, value in items:
    name = f"{prefix}{key}"
    if hasattr(value, "items"):
      out.update(flat_hparams(value, name + "."))
    elif isinstance(value, bool | str):
      out[name] = value
    elif isinstance(value, int | float | np.integer | np.floating):
      out[name] = float(value)
    else:
      out[name] = str(value)
  return out


def eval_prefix(workdir: str, out_dir: str) -> str:
  """The tag prefix of an evaluation written to `out_dir`: "eval" for the workdir's own
  `<workdir>/eval`, else eval_<out_dir's name> ("eval_real" stays "eval_real", "gt" reads
  "eval_gt"), so another test set never mixes its points into the default curves."""
  if os.path.realpath(out_dir) == os.path.realpath(os.path.join(workdir, EVAL)):
    return EVAL
  name = os.path.basename(os.path.normpath(os.path.abspath(out_dir)))
  name = re.sub(r"[^A-Za-z0-9_.-]", "_", name.removeprefix(EVAL + "_")) or "other"
  return f"{EVAL}_{name}"
