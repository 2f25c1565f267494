"""Evaluates SpherePose with the standard NOCS protocol: `python -m sphere_jax.cli.evaluate`.

# a trained workdir: predict its config's test set, write result pickles, score, report
python evaluate.py --workdir workdirs/synthetic [--config.data.root=data/other]

# any folder of standard NOCS result pickles (ours or another method's)
python evaluate.py --results path/to/results --out report_dir [--dataset housecat6d]
# predict.py's pickles of the official images: the ground truth from the dataset root
python evaluate.py --results predictions --gt data/NOCS

The workdir's config.json is the run's whole config; `--config.a.b=V` overrides a field of it
(e.g. another test set). Without --step the newest checkpoint that reads is used (a damaged
newer one is named in a warning and kept). The config is checked before any work; errors end
with one short message (--traceback for the full trace).

Unless the run's config.train.tensorboard is off, the metrics also go to the workdir's
TensorBoard run at the checkpoint's step: eval/IoU50, eval/5deg2cm/mug, ..., and the image
eval/ap_curves; a report written elsewhere (--out DIR) goes under eval_<DIR's name>/ instead.
"""

import os
import time

from absl import flags

from sphere_jax import command_line

USAGE = """\
Evaluates a training workdir with the NOCS protocol, or scores a folder of result pickles.
usage: python evaluate.py --workdir=DIR [--config.a.b=V] | --results=DIR [--gt=ROOT] [--out=DIR]"""


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  del argv  # --config.a.b=V overrides are taken off the command line by command_line.run
  flags.DEFINE_string("workdir", None, "a training workdir (config.json + checkpoints)",
                      flag_values=fv)  # fmt: skip
  flags.DEFINE_string("checkpoint", None, "alias of --workdir", flag_values=fv)
  flags.DEFINE_integer("step", None, "checkpoint step (default: the newest that reads)",
                       flag_values=fv)  # fmt: skip
  flags.DEFINE_string("results", None, "score this folder of result pickles only",
                      flag_values=fv)  # fmt: skip
  flags.DEFINE_enum("dataset", "nocs", ["nocs", "housecat6d"], "protocol for --results",
                    flag_values=fv)  # fmt: skip
  flags.DEFINE_string(
    "out", None, "report folder: metrics.json, table.md, plots, results/ (default "
    "<workdir>/eval, TensorBoard tags eval/...; elsewhere: eval_<its name>/...; with --results: "
    "that folder)", flag_values=fv,
  )  # fmt: skip
  flags.DEFINE_integer("max_images", None, "evaluate only the first N test images",
                       flag_values=fv)  # fmt: skip
  flags.DEFINE_integer("overlays", 4, "pose overlay images to draw", flag_values=fv)
  flags.DEFINE_string(
    "gt", None, "with --results: a dataset root whose labels (or official gts/ pickles) give "
    "each result's ground truth, for pickles that carry none (predict.py's)", flag_values=fv,
  )  # fmt: skip
  flags.DEFINE_bool(
    "ignore_manifest", False, "with --results: score the folder even where its manifest.json "
    "says it is incomplete or mixed", flag_values=fv,
  )  # fmt: skip


def check_results_folder(results_dir: str, ignore_manifest: bool) -> None:
  """`--results`: the folder against its manifest.json (eval/manifest.py). Incomplete or mixed:
  refused, or a warning with --ignore_manifest; no manifest (another method's): a warning."""
  import warnings

  from sphere_jax.eval import manifest

  check = manifest.check_folder(results_dir)
  if check.manifest is None:
    warnings.warn(
      f"{results_dir} has no {manifest.MANIFEST}: whether it holds every image of its test set "
      "cannot be checked (evaluate.py and predict.py write one)",
      stacklevel=2,
    )
  elif check.problems and ignore_manifest:
    warnings.warn(f"{results_dir}: {'; '.join(check.problems)}; scored as it is", stacklevel=2)
  elif check.problems:
    raise ValueError(
      f"{results_dir}: {'; '.join(check.problems)}; rerun what wrote it, or pass "
      "--ignore_manifest to score the folder as it is"
    )


def score_results(
  results_dir: str, dataset: str, out_dir: str, name: str = "ours", gt_root: str | None = None
):
  from sphere_jax.eval import report, results_io

  metrics = results_io.evaluate_folder(results_dir, dataset=dataset, gt_root=gt_root)
  # NOCS-protocol folders may be CAMERA25 or REAL275: only HouseCat6D's baseline is certain.
  baselines = report.PUBLISHED.get("housecat6d") if dataset == "housecat6d" else None
  masks = "gt" if dataset == "housecat6d" else None  # HouseCat6D's protocol: GT instance masks
  return metrics, report.write_report(metrics, out_dir, name=name, masks=masks, baselines=baselines)


def evaluate_workdir(workdir: str, config, out_dir: str, step, max_images, overlays):
  """Predicts the test set of `config` (the workdir's, with any overrides; None: its
  config.json as it is) and reports it."""
  from sphere_jax.data import datasets
  from sphere_jax.eval import report, results_io, runner, visualize
  from sphere_jax.inference import Predictor
  from sphere_jax.io import safe_pickle

  if config is None:
    from sphere_jax import config as config_lib

    config = config_lib.read_config(workdir)
  predictor = Predictor.from_checkpoint(workdir, step=step, config=config)
  config = predictor.config
  source = datasets.test_source(config)
  results_dir = os.path.join(out_dir, "results")
  start = time.perf_counter()
  stats = runner.write_results(
    predictor,
    source,
    results_dir,
    max_images=max_images,
    gt_masks=config.data.test_masks == "gt",
  )
  seconds = time.perf_counter() - start
  if stats.removed:
    print(
      f"note: removed {stats.removed} result pickles of an earlier evaluation from {results_dir}"
    )
  print(
    f"predicted {stats.instances} instances in {stats.images} images "
    f"({stats.skipped} detections skipped) in {seconds:.1f} s "
    f"({stats.instances / max(seconds, 1e-9):.1f} instances/s incl. data loading)"
    + (
      f"; {stats.impossible} predictions have a box side <= 0 (an undertrained model?)"
      if stats.impossible
      else ""
    )
  )
  protocol = "housecat6d" if config.data.name == "housecat6d" else "nocs"
  metrics = results_io.evaluate_folder(results_dir, dataset=protocol)
  errors = None
  if stats.pred_nocs is not None:
    errors = report.nocs_errors(stats.pred_nocs, stats.gt_nocs)
  baselines = report.PUBLISHED.get(config.data.name)  # the paper's rows, for real datasets
  files = report.write_report(
    metrics,
    out_dir,
    name=f"sphere-jax ({config.data.name})",
    masks=stats.masks,  # a GT-mask run's rows say "(GT masks)"
    baselines=baselines,
    nocs_error=errors,
    dataset=config.data.name,  # the paper's NOCS-error rows stand beside REAL275 runs only
  )
  if config.train.get("tensorboard", True):
    _write_tensorboard(workdir, out_dir, predictor.step, metrics, errors, max_images)
  if overlays:
    shown = [source[i] for i in range(min(overlays, stats.images))]
    results = []
    for image in shown:
      path = os.path.join(results_dir, image.name)
      results.append(safe_pickle.read(path, what="result file"))
    visualize.write_pose_images(
      results,
      [im.rgb for im in shown],
      [im.intrinsics for im in shown],
      os.path.join(out_dir, "overlays"),
      max_images=overlays,
      class_names=predictor.class_names,  # boxes labelled by class, beside the legend
    )
  return files


def _write_tensorboard(workdir, out_dir, step, metrics, errors, max_images) -> None:
  """The evaluation into the workdir's TensorBoard run, at the checkpoint's step."""
  from sphere_jax.eval import report
  from sphere_jax.io import tensorboard_events

  if max_images is not None:  # a subset's APs are not the checkpoint's: never plotted as such
    print("TensorBoard: not written (--max_images evaluates a subset of the test set)")
    return
  prefix = tensorboard_events.eval_prefix(workdir, out_dir)
  title = os.path.basename(os.path.normpath(os.path.abspath(workdir))) + f" step {step}"
  try:
    report.write_tensorboard(metrics, workdir, step, prefix, nocs_error=errors, title=title)
  except OSError as e:  # a read-only workdir evaluated with --out elsewhere: the report stands
    print(f"warning: TensorBoard events not written into {workdir}: {e}")
    return
  print(f"TensorBoard: {prefix}/... at step {step} in {workdir}")


def evaluate_from_flags(fv: flags.FlagValues) -> int:
  from sphere_jax import compile_cache

  if fv.out and fv.out.endswith(".json"):  # --out is a folder for every command
    raise ValueError(f"--out={fv.out}: a folder, not a file (metrics.json goes under it)")
  if (fv.ignore_manifest or fv.gt) and not fv.results:
    raise ValueError("--ignore_manifest and --gt are for --results folders")
  if fv.results:
    if fv[command_line.OVERRIDES_FLAG].value:
      raise ValueError("--config.a.b=V overrides a workdir's config: --results takes none")
    out_dir = fv.out or fv.results
    check_results_folder(fv.results, fv.ignore_manifest)
    if fv.gt and not os.path.isdir(fv.gt):
      raise FileNotFoundError(f"--gt {fv.gt}: no such dataset root")
    _, files = score_results(fv.results, fv.dataset, out_dir, gt_root=fv.gt)
    print(f"metrics written to {files.metrics_json}")
    return 0
  workdir = fv.workdir or fv.checkpoint
  if not workdir:
    raise ValueError("pass --workdir (or --checkpoint) DIR, or --results DIR")
  compile_cache.enable()  # $SPHERE_JAX_CACHE=off disables it
  from sphere_jax import config as config_lib

  config = config_lib.read_config(workdir, overrides=fv[command_line.OVERRIDES_FLAG].value)
  where = os.path.join(workdir, "config.json")
  config_lib.check_registered(config, config_lib.extensions.MODEL_FIELDS, where=where)
  out_dir = fv.out or os.path.join(workdir, "eval")
  files = evaluate_workdir(workdir, config, out_dir, fv.step, fv.max_images, fv.overlays)
  print(f"report written to {os.path.dirname(files.metrics_json)}")
  return 0


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None: exits with the status) or these flags from Python."""
  return command_line.run(USAGE, define_flags, evaluate_from_flags, argv, workdir_overrides=True)


if __name__ == "__main__":
  main()
