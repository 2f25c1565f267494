"""Smoke tests of the command lines: train.py's workdir guard and config check, evaluate.py."""

import json
import os
import pickle
import subprocess
import sys

import numpy as np
import train_worker

from sphere_jax.config import NOCS_CATEGORIES

HEADLINE = ("IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")


def _python(*args, cwd, timeout=300):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  return subprocess.run(
    [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
  )


def test_train_refuses_a_workdir_with_checkpoints(tmp_path):
  workdir = tmp_path / "run"
  os.makedirs(workdir / "checkpoints" / "500")
  done = _python(os.path.join(train_worker.REPO_ROOT, "train.py"), "--workdir", str(workdir),
                 cwd=tmp_path)  # fmt: skip
  assert done.returncode != 0
  assert "already holds checkpoints: pass --resume" in done.stderr.strip().splitlines()[-2]
  # It stopped before doing anything: no dataset generated, nothing written to the workdir.
  assert not os.path.exists(tmp_path / "data")
  assert sorted(os.listdir(workdir)) == ["checkpoints"]


def test_a_bad_enum_fails_before_data_and_workdir_in_two_quiet_lines(tmp_path):
  workdir = tmp_path / "run"
  done = _python(os.path.join(train_worker.REPO_ROOT, "train.py"), "--workdir", str(workdir),
                 "--config.model.attention=flash", cwd=tmp_path, timeout=120)  # fmt: skip
  assert done.returncode == 1
  assert done.stderr.strip().splitlines() == [
    "error: bad config: model.attention='flash': expected one of softmax|chunked|linear",
    "(the full traceback: --traceback or SPHERE_JAX_TRACEBACK=1)",
  ]
  assert done.stdout == ""
  assert not os.path.exists(workdir) and not os.path.exists(tmp_path / "data")


def test_evaluate_checks_the_workdir_config_before_loading(tmp_path):
  from sphere_jax.config import default_config

  workdir = tmp_path / "run"
  os.makedirs(workdir)
  saved = default_config().to_dict()
  saved["model"]["grid"] = "cube"
  with open(workdir / "config.json", "w") as f:
    json.dump(saved, f)
  done = _python(os.path.join(train_worker.REPO_ROOT, "evaluate.py"), "--workdir", str(workdir),
                 cwd=tmp_path, timeout=120)  # fmt: skip
  assert done.returncode == 1
  assert done.stderr.strip().splitlines()[0] == (
    "error: bad config: model.grid='cube': expected one of healpix|equirectangular|super_fibonacci"
  )
  assert sorted(os.listdir(workdir)) == ["config.json"]


def _rotation_x(degrees: float) -> np.ndarray:
  a = np.radians(degrees)
  return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def _rt(rotation, size, translation) -> np.ndarray:
  rt = np.eye(4)
  rt[:3, :3] = rotation * np.linalg.norm(size)
  rt[:3, 3] = translation
  return rt


def _write_results(folder):
  """Three images, every class; all poses exact except the camera's and the laptop's."""
  rng = np.random.default_rng(0)
  os.makedirs(folder)
  class_ids = (0, 1, 2, 3, 4, 5, 0, 3, 5)
  for i in range(3):
    gt_ids, gt_rts, gt_scales, pred_rts = [], [], [], []
    for k, c in enumerate(class_ids[3 * i : 3 * i + 3]):
      q, r = np.linalg.qr(rng.normal(size=(3, 3)))
      q = q * np.sign(np.diag(r))
      q *= np.sign(np.linalg.det(q))
      size = rng.uniform(0.05, 0.3, 3)
      t = np.array([0.3 * (k - 1), 0.1 * i, 0.8 + 0.4 * k])
      gt_ids.append(c + 1)
      gt_rts.append(_rt(q, size, t))
      gt_scales.append(size / np.linalg.norm(size))
      name = NOCS_CATEGORIES[c]
      # camera: 7 deg off (inside 10, outside 5); laptop: 3 cm off (inside 5, outside 2).
      rot = q @ _rotation_x(7.0) if name == "camera" else q
      shift = np.array([0.03, 0, 0]) if name == "laptop" else 0
      pred_rts.append(_rt(rot, size, t + shift))
    result = {
      "image_path": f"camera/val/00000/{i:04d}",
      "gt_class_ids": np.array(gt_ids, np.int32),
      "gt_bboxes": np.zeros((len(gt_ids), 4), np.int32),
      "gt_RTs": np.array(gt_rts, np.float32),
      "gt_scales": np.array(gt_scales, np.float32),
      "gt_handle_visibility": np.ones(len(gt_ids), np.int32),
      "pred_class_ids": np.array(gt_ids, np.int32),
      "pred_bboxes": np.zeros((len(gt_ids), 4), np.int32),
      "pred_scores": np.ones(len(gt_ids), np.float32),
      "pred_RTs": np.array(pred_rts, np.float32),
      "pred_scales": np.array(gt_scales, np.float32),
    }
    with open(os.path.join(folder, f"results_val_00000_{i:04d}.pkl"), "wb") as f:
      pickle.dump(result, f)


def test_evaluate_results_folder_writes_metrics_json(tmp_path):
  results = tmp_path / "results"
  _write_results(str(results))
  out = tmp_path / "report" / "metrics.json"
  os.makedirs(out.parent)
  done = _python(os.path.join(train_worker.REPO_ROOT, "evaluate.py"), "--results", str(results),
                 "--out", str(out), cwd=tmp_path)  # fmt: skip
  assert done.returncode == 0, done.stderr[-4000:]
  with open(out) as f:
    metrics = json.load(f)["metrics"]
  classes = (*NOCS_CATEGORIES, "mean")
  for name in HEADLINE:
    assert set(metrics[name]) == set(classes), name
  want = {name: {c: 100.0 for c in NOCS_CATEGORIES} for name in HEADLINE}
  for name in ("5deg2cm", "5deg5cm"):
    want[name]["camera"] = 0.0
  for name in ("5deg2cm", "10deg2cm"):
    want[name]["laptop"] = 0.0
  for name in HEADLINE:
    for c in NOCS_CATEGORIES:
      if name == "IoU75" and c in ("camera", "laptop"):
        continue  # the slightly wrong boxes' IoU is not pinned down here
      np.testing.assert_allclose(metrics[name][c], want[name][c], atol=1e-6, err_msg=f"{name} {c}")
    if name != "IoU75":
      np.testing.assert_allclose(metrics[name]["mean"], np.mean(list(want[name].values())),
                                 atol=1e-6, err_msg=name)  # fmt: skip
