"""Tests of predict.py and sphere_jax/predict/run.py + outputs.py.

A stand-in model with known poses checks what is written (the JSON, the NOCS result pickle
read back by the evaluation's own reader, the overlay) and the run's error handling; the
acceptance test runs the real CLI on a trained tiny model and compares its poses with what
`evaluate.py`'s runner writes for the same test images.
"""

import json
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import train_worker
from nocs_fixture import build_nocs_fixture

from configs import real275
from sphere_jax import inference
from sphere_jax.config import NOCS_CATEGORIES
from sphere_jax.data import datasets
from sphere_jax.eval import results_io, runner
from sphere_jax.inference import PosePrediction
from sphere_jax.predict import inputs, outputs, run

H, W = 48, 64
PREDICT = os.path.join(train_worker.REPO_ROOT, "predict.py")


def _rotation(angle: float) -> np.ndarray:
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)


class KnownPoses:
  """`predict` with the Predictor's signature; mask j gets rotation(j) and size (j + 1) * s0."""

  class_names = NOCS_CATEGORIES
  config = None
  fill_holes = False

  def __init__(self):
    self.calls = []

  def predict(
    self, rgb, depth, intrinsics, masks, class_ids, *, symmetric=None, depth_scale=1.0, bboxes=None
  ):
    self.calls.append(
      dict(
        depth=depth,
        intrinsics=intrinsics,
        depth_scale=depth_scale,
        class_ids=np.asarray(class_ids),
        bboxes=bboxes,
      )
    )
    out = []
    for j, mask in enumerate(masks):
      if np.count_nonzero(mask & (depth > 0)) <= 16:
        out.append(None)
        continue
      t = np.array([0.01 * j, -0.02, float(np.median(depth[mask]))], np.float32)
      size = (j + 1) * np.array([0.1, 0.2, 0.05], np.float32)
      out.append(PosePrediction(_rotation(0.3 * j + 0.1), t, size, np.zeros((4, 3)), 0.25 * j))
    return out


def _png(path, array) -> str:
  os.makedirs(os.path.dirname(path), exist_ok=True)
  assert cv2.imwrite(str(path), array)
  return str(path)


def _nocs_image(folder, stem, depth_shape=(H, W)):
  """Colour, 800 mm depth, id mask (instance 2: a 10x10 square; 5: 3 pixels) and meta."""
  _png(folder / f"{stem}_color.png", np.full((H, W, 3), 90, np.uint8))
  _png(folder / f"{stem}_depth.png", np.full(depth_shape, 800, np.uint16))
  ids = np.full((H, W), 255, np.uint8)
  ids[10:20, 20:30] = 2
  ids[40, 1:4] = 5
  _png(folder / f"{stem}_mask.png", ids)
  with open(folder / f"{stem}_meta.txt", "w") as f:
    f.write("2 6 03797390 mug0\n5 1 02876657 bottle0\n")


def test_a_run_writes_poses_json_result_pickle_and_overlay(tmp_path):
  folder = tmp_path / "val"
  _nocs_image(folder, "0000")
  model = KnownPoses()
  files = inputs.list_images(str(folder), str(folder), str(folder))
  summary = run.predict_images(
    model,
    files,
    str(tmp_path / "out"),
    intrinsics=inputs.Intrinsics("camera"),
    show_progress=False,
  )
  assert summary == run.RunSummary(1, 1, 1, str(tmp_path / "out"))
  (call,) = model.calls
  assert call["depth_scale"] == 1.0  # the depth handed over is metres: 800 mm * 0.001
  np.testing.assert_array_equal(call["depth"], np.full((H, W), np.float32(800) / 1000))
  np.testing.assert_array_equal(call["intrinsics"], [577.5, 577.5, 319.5, 239.5])
  np.testing.assert_array_equal(call["class_ids"], [5, 0])  # meta: mug (6), bottle (1)
  np.testing.assert_array_equal(call["bboxes"], [[10, 20, 20, 30], [40, 1, 41, 4]])
  assert sorted(os.listdir(tmp_path / "out")) == [
    "0000_overlay.png",
    "0000_poses.json",
    "manifest.json",
    "results_0000.pkl",
  ]
  manifest = json.load(open(tmp_path / "out" / "manifest.json"))
  assert manifest["complete"] and manifest["files"] == ["results_0000.pkl"]
  # A second run of the same image names into this --out: refused unless --overwrite.
  with pytest.raises(ValueError, match=r"--out .*out already holds 3 output files of these image "
                     r"names \(first: .*0000_poses\.json\).*pass --overwrite"):  # fmt: skip
    run.check_no_overwrite(files, str(tmp_path / "out"), overwrite=False)
  run.check_no_overwrite(files, str(tmp_path / "out"), overwrite=True)

  with open(tmp_path / "out" / "0000_poses.json") as f:
    doc = json.load(f)
  (pose,) = doc["instances"]
  assert (pose["class_name"], pose["class_id"], pose["mask_index"]) == ("mug", 6, 0)
  assert pose["source"] == "instance 2" and pose["bbox"] == [10, 20, 20, 30]
  np.testing.assert_array_equal(pose["rotation"], _rotation(0.1))
  np.testing.assert_array_equal(pose["translation"], np.float32([0.0, -0.02, 0.8]))
  np.testing.assert_array_equal(pose["size"], np.float32([0.1, 0.2, 0.05]))
  assert pose["score"] == 0.0 and pose["detection_score"] == 1.0
  (skip,) = doc["skipped"]
  assert (skip["class_name"], skip["mask_index"]) == ("bottle", 1)
  assert "16 or fewer" in skip["reason"]

  # The result pickle as the evaluation reads it (its own checks run): NOCS RT convention.
  (result,) = results_io.load_results(str(tmp_path / "out"))
  size = np.float32([0.1, 0.2, 0.05]).astype(np.float64)
  expected = np.eye(4)
  expected[:3, :3] = _rotation(0.1) * np.linalg.norm(size)
  expected[:3, 3] = [0.0, -0.02, 0.8]
  np.testing.assert_allclose(result["pred_RTs"], expected[None], rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(result["pred_scales"], [size / np.linalg.norm(size)], rtol=1e-6)
  np.testing.assert_array_equal(result["pred_class_ids"], [6])
  np.testing.assert_array_equal(result["pred_scores"], [1.0])
  assert result["gt_RTs"].shape == (0, 4, 4)

  overlay = cv2.imread(str(tmp_path / "out" / "0000_overlay.png"))[:, :, ::-1]
  assert overlay.shape == (H, W, 3)
  assert np.any(np.all(overlay == (255, 0, 0), axis=-1))  # a red predicted box


@pytest.mark.parametrize("fault", ["nan_translation", "negative_size"])
def test_an_impossible_pose_is_flagged_and_counted(tmp_path, fault):
  """A NaN translation (degenerate weights): listed under "skipped" with its values, kept out of
  the result pickle. A box side <= 0 (an undertrained model): posed as evaluate.py poses it,
  flagged "impossible" in the poses file. Both counted in the summary."""

  class Degenerate(KnownPoses):
    def predict(self, *args, **kwargs):
      out = super().predict(*args, **kwargs)
      if fault == "nan_translation":
        return [p._replace(translation=p.translation * np.nan) if p else p for p in out]
      return [p._replace(size=p.size * [1, -1, 1]) if p else p for p in out]

  folder = tmp_path / "val"
  _nocs_image(folder, "0000")
  files = inputs.list_images(str(folder), str(folder), str(folder))
  summary = run.predict_images(
    Degenerate(),
    files,
    str(tmp_path / "out"),
    intrinsics=inputs.Intrinsics("camera"),
    show_progress=False,
  )
  with open(tmp_path / "out" / "0000_poses.json") as f:
    doc = json.load(f)  # valid JSON: no NaN written
  (result,) = results_io.load_results(str(tmp_path / "out"))
  if fault == "nan_translation":
    assert (summary.instances, summary.skipped, summary.impossible) == (0, 1, 1)
    assert doc["instances"] == []
    assert [s["reason"] for s in doc["skipped"]] == [
      outputs.NOT_FINITE_REASON,
      outputs.NO_POSE_REASON,
    ]
    assert doc["skipped"][0]["translation"] == ["nan", "nan", "nan"]
    assert result["pred_RTs"].shape == (0, 4, 4)
  else:
    assert (summary.instances, summary.skipped, summary.impossible) == (1, 1, 1)
    (posed,) = doc["instances"]
    assert posed["impossible"] == outputs.NOT_POSITIVE_REASON
    np.testing.assert_allclose(posed["size"], [0.1, -0.2, 0.05], rtol=1e-6)
    assert result["pred_RTs"].shape == (1, 4, 4)


def test_results_pickle_input_keeps_scores_and_ground_truth(tmp_path):
  folder = tmp_path / "val"
  _nocs_image(folder, "0000")
  masks = np.zeros((H, W, 2), bool)
  masks[5:15, 5:15, 0] = True
  masks[30:40, 30:45, 1] = True
  gt_rt = np.eye(4)
  gt_rt[:3, 3] = (0, 0, 0.8)
  seg = {
    "image_path": "data/camera/val/00000/0000",
    "pred_class_ids": np.array([4, 2]),
    "pred_masks": masks,
    "pred_scores": np.array([0.75, 0.5], np.float32),
    "pred_bboxes": np.array([[4, 4, 16, 16], [29, 29, 41, 46]], np.int32),
    "gt_class_ids": np.array([4]),
    "gt_bboxes": np.array([[5, 5, 15, 15]]),
    "gt_RTs": gt_rt[None],
    "gt_scales": np.array([[0.3, 0.3, 0.3]]),
  }
  import pickle

  os.makedirs(tmp_path / "seg")
  with open(tmp_path / "seg" / "results_val_00000_0000.pkl", "wb") as f:
    pickle.dump(seg, f)
  model = KnownPoses()
  files = inputs.list_images(str(folder), str(folder), str(tmp_path / "seg"))
  run.predict_images(
    model, files, str(tmp_path / "out"), intrinsics=inputs.Intrinsics("real"), show_progress=False
  )
  np.testing.assert_array_equal(model.calls[0]["bboxes"], seg["pred_bboxes"])  # the file's boxes
  (result,) = results_io.load_results(str(tmp_path / "out"))
  np.testing.assert_array_equal(result["pred_scores"], seg["pred_scores"])
  np.testing.assert_array_equal(result["pred_class_ids"], [4, 2])
  np.testing.assert_array_equal(result["gt_RTs"], gt_rt[None].astype(np.float32))
  np.testing.assert_array_equal(result["gt_class_ids"], [4])
  with pytest.warns(UserWarning, match="have no GT instance"):  # only a can in the ground truth
    metrics = results_io.evaluate_folder(str(tmp_path / "out"))  # scorable as it stands
  assert metrics is not None


def test_a_bad_image_stops_the_run_naming_it_and_leaves_no_partial_files(tmp_path):
  folder = tmp_path / "val"
  _nocs_image(folder, "0000")
  _nocs_image(folder, "0001", depth_shape=(H, W + 1))
  files = inputs.list_images(str(folder), str(folder), str(folder))
  with pytest.raises(ValueError, match=r"0001_depth.png is 65x48 \(WxH\) but .*0001_color.png"):
    run.predict_images(
      KnownPoses(),
      files,
      str(tmp_path / "out"),
      intrinsics=inputs.Intrinsics("camera"),
      show_progress=False,
    )
  # The first image's files are whole; nothing of the second, no temporary files; the
  # manifest says the run did not finish, so `evaluate.py --results` refuses the folder.
  assert sorted(os.listdir(tmp_path / "out")) == [
    "0000_overlay.png",
    "0000_poses.json",
    "manifest.json",
    "results_0000.pkl",
  ]
  assert json.load(open(tmp_path / "out" / "manifest.json"))["complete"] is False


@pytest.mark.parametrize(
  "depth_file, scale, message",
  [
    (None, 1.0, r"--depth_scale 1: the masked objects lie 800 m away \(median\), farther"),
    ("metres.npy", 0.001, r"--depth_scale 0\.001: the masked objects lie 0\.0008 m away"),
    ("photo.png", 0.001, r"photo\.png is a 3-channel 8-bit image whose G channel reaches 200: a "
     r"colour image, not depth"),
  ],
)  # fmt: skip
def test_depth_in_the_wrong_unit_or_a_photo_is_named_with_the_flag(
  tmp_path, depth_file, scale, message
):
  """Millimetres read as metres, metres read as millimetres, a colour photo as depth: each
  stops the run naming --depth (and --depth_scale), before any pose is written."""
  folder = tmp_path / "val"
  _nocs_image(folder, "0000")
  depth = str(folder / "0000_depth.png")
  if depth_file == "metres.npy":
    depth = str(tmp_path / depth_file)
    np.save(depth, np.full((H, W), 0.8, np.float32))
  elif depth_file == "photo.png":
    depth = _png(tmp_path / depth_file, np.full((H, W, 3), 200, np.uint8))
  files = inputs.list_images(str(folder / "0000_color.png"), depth, str(folder / "0000_mask.png"))
  with pytest.raises(ValueError, match=r"--depth .*" + message) as e:
    run.predict_images(
      KnownPoses(),
      files,
      str(tmp_path / "out"),
      intrinsics=inputs.Intrinsics("camera"),
      depth_scale=scale,
      show_progress=False,
    )
  if depth_file != "photo.png":
    assert "pass the metres per depth unit as --depth_scale" in str(e.value)
  assert not os.path.exists(tmp_path / "out")


class PointStatistics(inference.ImagePoser):
  """A pose function of the sampled arrays alone (t = the points' mean, size = their extent,
  R turned by the RANSAC seed): equal outputs mean equal samples, boxes, depth and seeds."""

  def __init__(self, config):
    self.config, self.seed, self.batch_size = config, 0, 3
    self.num_points, self.crop_size = config.data.num_points, config.model.crop_size
    self.num_classes, self.class_names = 6, NOCS_CATEGORIES

  def _run(self, inputs):
    points, rgb, _, _, category, seed = inputs
    angle = (seed % 997).astype(np.float64) / 997 + category
    rotation = np.stack([_rotation(a) for a in angle])
    size = np.ptp(points, axis=1) + 1e-3
    inliers = rgb.mean(axis=(1, 2))
    return PosePrediction(rotation, points.mean(1), size, np.zeros((len(points), 4, 3)), inliers)


def test_real275_detections_pose_as_the_runner_poses_them(tmp_path):
  """REAL275's protocol: Mask R-CNN detections from a results pickle (their own boxes, class
  ids and scores), filled depth, the REAL camera; predict gives the runner's result pickle."""
  build_nocs_fixture(str(tmp_path))
  config = real275.get_config()
  config.data.root = str(tmp_path)
  config.data.test_results = "REAL275"
  config.data.num_points = 64
  runner.write_results(
    PointStatistics(config), datasets.test_source(config), str(tmp_path / "eval"), progress=False
  )
  (theirs,) = results_io.load_results(str(tmp_path / "eval"))
  scene = str(tmp_path / "real" / "test" / "scene_1")
  files = inputs.list_images(scene, scene, str(tmp_path / "segmentation_results" / "REAL275"))
  for fill, out in (("auto", "out"), ("off", "raw")):
    run.predict_images(
      PointStatistics(config),
      files,
      str(tmp_path / out),
      intrinsics=inputs.Intrinsics("real"),
      fill_depth=fill,
      show_progress=False,
    )
  (ours,) = results_io.load_results(str(tmp_path / "out"))
  assert len(ours["pred_class_ids"]) == 2  # the fixture's 3 detections, one of 10 pixels
  with open(tmp_path / "out" / "0000_poses.json") as f:
    assert [p["mask_index"] for p in json.load(f)["skipped"]] == [2]
  for key in ("pred_class_ids", "pred_scores", "pred_bboxes", "gt_class_ids", "gt_RTs"):
    np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)
  np.testing.assert_allclose(ours["pred_RTs"], theirs["pred_RTs"], rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(ours["pred_scales"], theirs["pred_scales"], rtol=1e-6, atol=1e-7)
  # REAL275 test depth is hole-filled (auto, as the config's test reader): unfilled differs.
  (raw,) = results_io.load_results(str(tmp_path / "raw"))
  assert not np.allclose(raw["pred_RTs"], theirs["pred_RTs"], rtol=1e-6, atol=1e-7)


def _cli(*args, cwd, env=None, timeout=300):
  env = env or train_worker.subprocess_env(os.path.join(cwd, "compile_cache"), num_devices=1)
  return subprocess.run(
    [sys.executable, PREDICT, *args],
    capture_output=True,
    text=True,
    cwd=cwd,
    env=env,
    timeout=timeout,
  )


def test_cli_bad_flags_end_with_one_error_line(tmp_path):
  folder = tmp_path / "val"
  _nocs_image(folder, "0000")
  rgb = str(folder / "0000_color.png")
  common = ["--rgb", rgb, "--depth", str(folder / "0000_depth.png"), "--out", str(tmp_path / "o")]
  done = _cli(*common, "--masks", rgb, "--intrinsics", "kinect", "--workdir", "w", cwd=tmp_path)
  assert done.returncode == 1
  assert "error: --intrinsics 'kinect' is neither a file" in done.stderr.strip().splitlines()[-2]
  done = _cli(*common, "--masks", rgb, "--intrinsics", "camera", cwd=tmp_path)
  assert done.returncode == 1 and "pass exactly one of --workdir" in done.stderr
  assert not os.path.exists(tmp_path / "o")


@pytest.mark.slow
def test_cli_poses_equal_the_evaluation_runners(tmp_path_factory, tmp_path):
  """predict.py on one test image (--workdir) and on a folder of two (--model, the exported
  artefact) gives evaluate.py's poses.

  The runner runs one instance per batch here, as predict.py does for these one-instance
  images: XLA's float results differ by ~1e-7 between batch shapes, and the 8-step model's
  RANSAC finds no inliers on some instances, where the fallback fit on all pairs is
  ill-conditioned enough to turn 1e-7 into a different rotation. Same shapes: same bits.
  """
  from sphere_jax.config import read_config
  from sphere_jax.data import datasets
  from sphere_jax.eval import runner
  from sphere_jax.inference import Predictor, export

  base = str(tmp_path_factory.getbasetemp())
  workdir = train_worker.trained_workdir(base)
  config = read_config(workdir)
  config.eval.batch_size = 1
  predictor = Predictor.from_checkpoint(workdir, config=config)
  source = datasets.test_source(predictor.config)
  runner.write_results(predictor, source, str(tmp_path / "eval"), max_images=3, progress=False)
  images = [source[i] for i in range(3)]
  # One image (the official NOCS files, classes from its _meta.txt), then a folder of two.
  first = images[0].prefix
  single = ["--rgb", first + "_color.png", "--depth", first + "_depth.png"]
  single += ["--masks", first + "_mask.png"]
  pair = tmp_path / "pair"
  os.makedirs(pair)
  for image in images[1:]:
    for suffix in ("_color.png", "_depth.png", "_mask.png", "_meta.txt"):
      shutil.copy(image.prefix + suffix, pair / (os.path.basename(image.prefix) + suffix))
  model = str(tmp_path / "model.jaxexport")
  export.write(model, *export.export_predictor(Predictor.from_checkpoint(workdir), ("cpu",)))
  single = ["--workdir", workdir, *single]
  folder = ["--model", model, "--rgb", str(pair), "--depth", str(pair), "--masks", str(pair)]
  env = train_worker.subprocess_env(os.path.join(base, "predict_cache"), num_devices=1)
  for flags, out in ((single, "out1"), (folder, "out2")):
    done = _cli(
      *flags, "--intrinsics", "camera", "--out", str(tmp_path / out), cwd=tmp_path, env=env
    )
    assert done.returncode == 0, done.stderr

  def by_name(folder):
    return {os.path.basename(r["result_path"]): r for r in results_io.load_results(folder)}

  evaluated = by_name(str(tmp_path / "eval"))
  predicted = {**by_name(str(tmp_path / "out1")), **by_name(str(tmp_path / "out2"))}
  assert len(predicted) == 3
  compared = 0
  for image, out in zip(images, ("out1", "out2", "out2")):
    stem = os.path.basename(image.prefix)
    ours, theirs = predicted[f"results_{stem}.pkl"], evaluated[image.name]
    np.testing.assert_array_equal(ours["pred_class_ids"], theirs["pred_class_ids"])
    np.testing.assert_allclose(ours["pred_RTs"], theirs["pred_RTs"], atol=1e-5)
    np.testing.assert_allclose(ours["pred_scales"], theirs["pred_scales"], atol=1e-5)
    with open(tmp_path / out / f"{stem}_poses.json") as f:
      doc = json.load(f)
    for pose, rt, scale in zip(doc["instances"], theirs["pred_RTs"], theirs["pred_scales"]):
      norm = np.cbrt(np.linalg.det(rt[:3, :3]))  # the runner's RT carries R ||s||
      np.testing.assert_allclose(pose["rotation"], rt[:3, :3] / norm, atol=1e-5)
      np.testing.assert_allclose(pose["translation"], rt[:3, 3], atol=1e-5)
      np.testing.assert_allclose(pose["size"], scale * norm, atol=1e-5)
      compared += 1
  assert compared == sum(int(image.valid.sum()) for image in images) > 0
