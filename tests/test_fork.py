"""A fork's own loss, grid and image backbone, all the way through, as CONTRIBUTING.md says.

The fork is docs/examples/my_fork/ copied into a temporary folder, a package of its own that
sphere-jax has never heard of; CONTRIBUTING.md's commands ("A fork's run, end to end") run there
exactly as written, each in a fresh process: train, evaluate, predict, export and a study that
varies the fork's loss. Only the workdir's config.json tells the later commands which modules
to import.
"""

import json
import os
import re
import shlex
import shutil
import subprocess
import sys

import pytest
import train_worker

REPO = train_worker.REPO_ROOT


def _commands() -> list[str]:
  with open(os.path.join(REPO, "CONTRIBUTING.md")) as f:
    text = f.read()
  section = text.split("### A fork's run, end to end", 1)[1]
  block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
  return [line for line in block.splitlines() if line.strip()]


def test_the_documented_commands_are_the_five_tools():
  tools = [shlex.split(line)[2] for line in _commands()]
  expected = ("train", "evaluate", "predict", "export", "study")
  assert tools == [f"sphere_jax.cli.{t}" for t in expected]


@pytest.mark.slow
def test_a_forks_loss_grid_and_backbone_train_evaluate_predict_export_and_study(tmp_path):
  shutil.copytree(os.path.join(REPO, "docs", "examples", "my_fork"), tmp_path / "my_fork")
  env = train_worker.subprocess_env(os.path.join(tmp_path, "cache"), num_devices=1)
  for line in _commands():
    argv = shlex.split(line)
    assert argv[0] == "python"
    done = subprocess.run(
      [sys.executable, *argv[1:]], cwd=tmp_path, env=env, capture_output=True, text=True,
      timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, f"{line}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"

  workdir = tmp_path / "workdirs" / "my_fork"
  saved = json.loads((workdir / "config.json").read_text())
  # Listed in the config, then the module its config file imported: recorded by train.py.
  assert saved["extensions"] == ["my_fork.grids", "my_fork.backbones", "my_fork.losses"]
  assert (saved["loss"]["name"], saved["model"]["grid"], saved["model"]["image_features"]) == (
    "squared_l2", "icosahedron", "patch_conv"
  )  # fmt: skip
  metrics = json.loads((workdir / "eval" / "metrics.json").read_text())
  assert "10deg5cm" in json.dumps(metrics)
  poses = json.loads((tmp_path / "predictions" / "0000_poses.json").read_text())
  assert poses["instances"] and all(len(i["rotation"]) == 3 for i in poses["instances"])
  assert os.path.getsize(tmp_path / "my_fork.jaxexport") > 0
  run = tmp_path / "studies" / "my_fork" / "loss.name=squared_l2" / "seed1"
  assert json.loads((run / "config.json").read_text())["extensions"][-1] == "my_fork.losses"
  assert (run / "eval" / "metrics.json").is_file()  # the new variant trained and evaluated
