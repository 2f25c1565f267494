"""The package alone: a wheel built from the checkout installs into a fresh environment, and the
tiny train, evaluate and predict run from it, in a folder that is not a checkout.

The wheel is built as `pip wheel --no-deps .` builds it, from a copy of the tracked files
(without build isolation, so the build needs no network); the fresh environment is a new venv
holding that wheel alone, its dependencies borrowed from this one through PYTHONPATH (a folder
on PYTHONPATH runs no .pth file, so this checkout's editable install stays out of it).
"""

import glob
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile

import pytest
import train_worker

REPO = train_worker.REPO_ROOT


def _run(argv, **kwargs):
  done = subprocess.run(argv, capture_output=True, text=True, timeout=600, **kwargs)
  assert done.returncode == 0, f"{argv}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
  return done


@pytest.mark.slow
def test_a_wheel_installs_and_runs_the_tiny_train_evaluate_and_predict(tmp_path):
  # The build runs on a copy of the tracked files: setuptools writes build/ and *.egg-info/
  # into the tree it builds.
  source = tmp_path / "source"
  tracked = _run(["git", "ls-files", "-z"], cwd=REPO).stdout.split("\0")
  for rel in filter(None, tracked):
    if os.path.isfile(os.path.join(REPO, rel)) and not os.path.islink(os.path.join(REPO, rel)):
      os.makedirs(source / os.path.dirname(rel), exist_ok=True)
      shutil.copy2(os.path.join(REPO, rel), source / rel)
  dist = tmp_path / "dist"
  pip = [sys.executable, "-m", "pip"]
  _run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist), str(source)])
  (wheel,) = glob.glob(str(dist / "sphere_jax-*.whl"))
  names = zipfile.ZipFile(wheel).namelist()
  assert "sphere_jax/configs/synthetic.py" in names  # the built-in configs ship inside
  assert "sphere_jax/cli/train.py" in names
  entry_points = next(n for n in names if n.endswith("entry_points.txt"))
  scripts = zipfile.ZipFile(wheel).read(entry_points).decode()
  assert "sphere-jax = sphere_jax.cli.main:main" in scripts

  env_dir = tmp_path / "env"
  _run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)])
  python = str(env_dir / "bin" / "python")
  # Run from outside the checkout, PYTHONPATH unset: its sphere_jax.egg-info would otherwise
  # read as the package already installed.
  clean = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
  _run([*pip, "--python", python, "install", "--no-deps", "-q", wheel], cwd=tmp_path, env=clean)
  env = train_worker.subprocess_env(str(tmp_path / "cache"), num_devices=1)
  env["PYTHONPATH"] = sysconfig.get_paths()["purelib"]  # the dependencies, not this checkout
  run = tmp_path / "run"
  run.mkdir()
  where = _run([python, "-c", "import sphere_jax; print(sphere_jax.__file__)"], cwd=run, env=env)
  assert where.stdout.strip().startswith(str(env_dir))  # the wheel's copy, not the checkout's

  tool = str(env_dir / "bin" / "sphere-jax")
  _run([tool, "train", "--config", "synthetic:size=tiny", "--config.train.num_steps=2",
        "--config.train.checkpoint_every=2", "--workdir", "w"], cwd=run, env=env)  # fmt: skip
  _run([tool, "evaluate", "--workdir", "w", "--max_images", "1", "--overlays", "0"], cwd=run,
       env=env)  # fmt: skip
  assert json.loads((run / "w" / "eval" / "metrics.json").read_text())
  image = "data/synthetic-tiny/camera/val/00000/0000"
  _run([tool, "predict", "--workdir", "w", "--rgb", f"{image}_color.png", "--depth",
        f"{image}_depth.png", "--masks", f"{image}_mask.png", "--intrinsics", "camera",
        "--out", "p"], cwd=run, env=env)  # fmt: skip
  poses = json.loads((run / "p" / "0000_poses.json").read_text())
  assert poses["instances"]
  assert not os.path.exists(run / "configs")  # nothing of a checkout was needed
