"""Predicts 6D poses and sizes of masked objects in RGB-D images (`sphere_jax.cli.predict`).

  python predict.py --workdir workdirs/synthetic --rgb 0000_color.png --depth 0000_depth.png \
      --masks 0000_mask.png --intrinsics camera --out predictions
  python predict.py --model model.jaxexport --rgb scene01/rgb --depth scene01/depth \
      --masks scene01/instance --intrinsics housecat6d --out predictions
  python predict.py --workdir W --rgb img.png --depth img_depth.png --masks masks/ \
      --classes mug,bowl --intrinsics 600,600,320,240 --out predictions

Writes per image <stem>_poses.json, results_<stem>.pkl (NOCS format) and <stem>_overlay.png
under --out, and lists the result pickles in its manifest.json; outputs of the same image names
already there (an earlier scene's 0000.png) are refused unless --overwrite. With --workdir,
`--config.a.b=V` overrides a field of the workdir's config.json.
"""

from absl import flags

from sphere_jax import command_line

USAGE = """\
Predicts the 6D pose and size of each masked object in RGB-D images (files or folders).
usage: python predict.py (--workdir DIR | --model FILE.jaxexport) --rgb --depth --masks \
--intrinsics [--classes] --out DIR"""


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  del argv
  flags.DEFINE_string(
    "workdir", None, "A training workdir (its config and checkpoint).", flag_values=fv
  )
  flags.DEFINE_string(
    "model", None, "An exported model (.jaxexport), instead of --workdir.", flag_values=fv
  )
  flags.DEFINE_integer(
    "step", None, "With --workdir: checkpoint step (default: latest).", flag_values=fv
  )
  flags.DEFINE_string("rgb", None, "Colour image, or a folder of them.", flag_values=fv)
  flags.DEFINE_string(
    "depth", None, "Depth image (uint16 PNG or .npy), or a folder.", flag_values=fv
  )
  flags.DEFINE_string(
    "masks",
    None,
    "Id mask PNG, folder of binary masks, or results_*.pkl; or folders.",
    flag_values=fv,
  )
  flags.DEFINE_string(
    "meta", None, "Id masks' classes: *_meta.txt or *_label.pkl (default: found).", flag_values=fv
  )
  flags.DEFINE_string(
    "classes", None, "Class per mask: names or 1-based ids, a,b,...", flag_values=fv
  )
  flags.DEFINE_string(
    "intrinsics",
    None,
    "camera | real | housecat6d | fx,fy,cx,cy | a 3x3 text file.",
    flag_values=fv,
  )
  flags.DEFINE_float("depth_scale", 0.001, "Metres per depth unit (0.001: mm).", flag_values=fv)
  flags.DEFINE_enum(
    "fill_depth",
    "auto",
    ["auto", "on", "off"],
    "Fill depth holes (auto: as the model's test set).",
    flag_values=fv,
  )
  flags.DEFINE_string(
    "out", None, "output folder (created): per image <stem>_poses.json, results_<stem>.pkl "
    "(NOCS result format), <stem>_overlay.png; manifest.json", flag_values=fv,
  )  # fmt: skip
  flags.DEFINE_bool(
    "overwrite", False, "replace outputs of the same image names already in --out",
    flag_values=fv,
  )


def predict_from_flags(fv: flags.FlagValues) -> int:
  for flag in ("rgb", "depth", "masks"):
    if not fv[flag].value:
      raise ValueError(f"--{flag} is required (see --help)")
  if not fv.intrinsics:
    raise ValueError("--intrinsics is required: camera, real, housecat6d, fx,fy,cx,cy or a file")
  if not fv.out:
    raise ValueError("--out is required: the folder the pose files go to")
  if bool(fv.workdir) == bool(fv.model):
    raise ValueError("pass exactly one of --workdir DIR and --model FILE.jaxexport")
  if fv.step is not None and not fv.workdir:
    raise ValueError("--step picks a checkpoint of --workdir; an exported model has one")
  from sphere_jax import compile_cache
  from sphere_jax.predict import inputs, run

  compile_cache.enable()  # a second run skips compilation ($SPHERE_JAX_CACHE=off: no cache)

  # Every input is checked before the model loads (seconds): a typo costs nothing.
  intrinsics = inputs.Intrinsics(fv.intrinsics)
  inputs.check_depth_scale(fv.depth_scale)
  files = inputs.list_images(fv.rgb, fv.depth, fv.masks, fv.meta)
  run.check_no_overwrite(files, fv.out, fv.overwrite)
  if fv.classes and any(inputs.mask_kind(f.masks) == "pickle" for f in files):
    raise ValueError("--classes: a results pickle carries its own pred_class_ids; leave it out")
  model = _load_model(fv)
  classes = inputs.parse_classes(fv.classes, run.class_names_of(model))
  summary = run.predict_images(
    model,
    files,
    fv.out,
    intrinsics=intrinsics,
    classes=classes,
    depth_scale=fv.depth_scale,
    fill_depth=fv.fill_depth,
    overwrite=fv.overwrite,
  )
  print(
    f"posed {summary.instances} instances in {summary.images} images "
    f"({summary.skipped} masks without enough depth; {summary.impossible} impossible poses, not "
    f"finite or with a box side <= 0, flagged in the poses files); written to {summary.out_dir}"
  )
  return 0


def _load_model(fv: flags.FlagValues):
  from sphere_jax import inference
  from sphere_jax.inference import served_model

  if fv.model:
    return inference.load_exported(fv.model)
  return served_model.load(
    fv.workdir, step=fv.step, overrides=fv[command_line.OVERRIDES_FLAG].value
  )


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None: exits with the status) or these flags from Python."""
  return command_line.run(USAGE, define_flags, predict_from_flags, argv, workdir_overrides=True)


if __name__ == "__main__":
  main()
