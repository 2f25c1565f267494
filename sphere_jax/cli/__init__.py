"""The command lines, one module per tool: thin absl flag modules over the library's layers.

Each tool is `python -m sphere_jax.cli.<tool>` or `sphere-jax <tool>` (the console script of
`main.py`); train.py, evaluate.py and predict.py at the top of a checkout call the first three.

  train          train a config into a workdir (`python train.py`)
  evaluate       NOCS-protocol evaluation of a workdir, or of a folder of result pickles
  predict        poses of masked objects in RGB-D images (files or folders)
  export         a workdir's inference path as one jax.export artefact
  study          ablation studies: variants x seeds, resumable, tabled
  config         print a resolved config (`python -m sphere_jax.config` too)
  summary        parameter counts per component, beside the paper's table
  synthetic      render the built-in synthetic dataset
  prepare        derive the label files the official NOCS downloads lack
  build_records  write a config's training set as record shards
  dinov2_check   check a DINOv2 weight file through the project's reader
  invariance     the whole model's SO(3) equivariance, measured (`python -m sphere_jax.invariance`)

Every tool follows `sphere_jax.command_line`: `--config NAME|FILE[:ARG]` with `--config.a.b=V`
overrides (or, for the tools that read a workdir, `--config.a.b=V` over its config.json), a
short `--help`, one-line errors. A tool imports JAX only once it runs, so `--help` is quick.
This package is the top floor (docs/architecture.md#floors): nothing else imports it.
"""

TOOLS = (
  "train",
  "evaluate",
  "predict",
  "export",
  "study",
  "config",
  "summary",
  "synthetic",
  "prepare",
  "build_records",
  "dinov2_check",
  "invariance",
)
