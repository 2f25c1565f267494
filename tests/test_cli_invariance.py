"""`python -m sphere_jax.cli.invariance`: --help, flag errors, and tiny runs (random weights on
configs/synthetic.py:size=tiny, and a workdir) writing the JSON and the plot."""

import json
import os
import subprocess
import sys

import pytest
import train_worker

from sphere_jax.cli import invariance

REPO = train_worker.REPO_ROOT
TINY = os.path.join(REPO, "configs", "synthetic.py:size=tiny")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  return train_worker.synthetic_root(str(tmp_path_factory.getbasetemp()))


def test_help_lists_the_flags_without_importing_jax():
  code = "import runpy, sys; sys.argv = ['x', '--help']\n"
  code += "try:\n  runpy.run_module('sphere_jax.cli.invariance', run_name='__main__')\n"
  code += "except SystemExit as e:\n  assert e.code == 0, e.code\n"
  code += "assert 'jax' not in sys.modules, 'jax imported for --help'\n"
  out = subprocess.run(
    [sys.executable, "-c", code],
    capture_output=True,
    text=True,
    cwd=REPO,
    env=dict(os.environ, PYTHONPATH=REPO),
    check=True,
  )
  for flag in (
    "--workdir",
    "--config",
    "--out",
    "--mode=both",
    "--render_mode=yaw",
    "--rotations=8",
  ):
    assert flag in out.stdout


def test_flag_errors(tmp_path, capsys):
  assert invariance.main(["--out", str(tmp_path)]) == 2
  assert "exactly one of --workdir and --config" in capsys.readouterr().err
  assert (
    invariance.main(
      [
        "--config",
        TINY,
        "--config.data.root=/nonexistent",
        "--out",
        str(tmp_path),
        "--mode",
        "split",
      ]
    )
    == 2
  )
  assert "python -m sphere_jax.cli.synthetic --out /nonexistent" in capsys.readouterr().err
  assert invariance.main(["--config", TINY, "--out", str(tmp_path), "--mode", "spin"]) == 2


def _tiny_run(out, *source, mode="both"):
  argv = [
    *source,
    "--out",
    str(out),
    "--mode",
    mode,
    "--rotations",
    "1",
    "--max_images",
    "1",
    "--render_objects",
    "1",
    "--render_turns",
    "1",
  ]
  assert invariance.main(argv) == 0
  with open(out / "invariance.json") as f:
    return json.load(f)


def test_random_weights_run_writes_json_and_plot(root, tmp_path, capsys):
  result = _tiny_run(tmp_path, "--config", TINY, f"--config.data.root={root}")
  summary = result["summary"]
  assert set(summary) == {"haar", "symmetries", "grid", "render"}
  assert summary["grid"]["name"] == "healpix" and summary["grid"]["cells"] == 48
  assert len(summary["grid"]["symmetries"]) == 8
  haar = summary["haar"]["all"]
  for key in (
    "rotation_deg",
    "rotation_all_pairs_deg",
    "feature:rgb",
    "feature:radius",
    "anchor:cells",
    "anchor:encoded",
    "anchor:nocs",
    "occupancy_agreement",
  ):
    assert haar[key]["count"] > 0
  assert haar["feature:rgb"]["max"] == 0  # colours do not move with the points
  assert summary["symmetries"]["all"]["anchor:cells"]["max"] < 1e-6  # the exact projection
  assert len(result["render"]["records"]["instance"]) + result["render"]["skipped"] == 1
  assert (tmp_path / "invariance.png").stat().st_size > 10_000
  printed = capsys.readouterr().out
  assert "symmetries:" in printed and "wrote " in printed


def test_workdir_run(root, tmp_path):
  from sphere_jax.config import write_config
  from sphere_jax.train import checkpoint as ckpt_lib
  from sphere_jax.train import state as state_lib

  config = train_worker.tiny_config(root)
  workdir = str(tmp_path / "run")  # one checkpoint as training writes it (no training)
  _, state, _ = state_lib.create_train_state(config, state_lib.build_model(config))
  checkpointer = ckpt_lib.Checkpointer(f"{workdir}/checkpoints", every=1, keep=1, with_data=False)
  checkpointer.save(1, state, force=True)
  checkpointer.close()
  write_config(config, workdir)
  result = _tiny_run(tmp_path / "out", "--workdir", workdir, mode="split")
  assert result["source"] == f"workdir {workdir}" and "render" not in result["summary"]
