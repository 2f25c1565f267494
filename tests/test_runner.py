"""The evaluation runner scores the detections the paper's protocol prescribes.

A REAL275-layout fixture (tests/nocs_fixture.py's renderer) carries a segmentation-results file
whose Mask R-CNN detections differ from the ground truth (other order, a spurious detection,
scores below 1). The REAL275 paper config must score those detections by default (DPDN's
`test_trainedwithMask` folder), GT masks only when asked, and say which in RunStats.
"""

import os
import pickle
import shutil

import numpy as np
import pytest
from nocs_fixture import build_nocs_fixture

from configs import camera25, housecat6d, real275
from sphere_jax.data import datasets
from sphere_jax.eval import results_io, runner
from sphere_jax.inference import PosePrediction
from sphere_jax.models import build


class StubPredictor:
  """Identity rotations at the sample centroid: enough to check which detections are written."""

  def __init__(self, config):
    self.config, self.seed, self.batch_size = config, 0, 4
    self.num_points, self.crop_size = config.data.num_points, config.model.crop_size
    self.anchors = np.asarray(build.grid(config.model).anchors)
    self.calls = []
    self.anchors = np.asarray(build.grid(config.model).anchors)

  def predict_samples(self, samples):
    self.calls.append(len(samples))
    b, m = len(samples), build.grid(self.config.model).num_cells
    return PosePrediction(
      rotation=np.tile(np.eye(3, dtype=np.float32), (b, 1, 1)),
      translation=np.stack([s.points.mean(0) for s in samples]).astype(np.float32),
      size=np.full((b, 3), 0.1, np.float32),
      nocs=np.zeros((b, m, 3), np.float32),
      inlier_ratio=np.ones(b, np.float32),
    )


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  """The NOCS fixture with its REAL275 results moved to DPDN's folder name."""
  root = str(tmp_path_factory.mktemp("nocs_runner"))
  build_nocs_fixture(root)
  seg = os.path.join(root, "segmentation_results")
  shutil.move(os.path.join(seg, "REAL275"), os.path.join(seg, "test_trainedwithMask"))
  return root


def _real275(root, **data):
  config = real275.get_config()
  config.data.root = root
  config.data.update(data)
  return config


def _run(config, out_dir):
  source = datasets.test_source(config)
  stats = runner.write_results(StubPredictor(config), source, out_dir, progress=False)
  with open(os.path.join(out_dir, "results_test_scene_1_0000.pkl"), "rb") as f:
    return stats, pickle.load(f)


def test_real275_config_scores_mask_rcnn_detections_by_default(root, tmp_path):
  config = _real275(root)
  assert config.data.test_masks == "mrcnn" and camera25.get_config().data.test_masks == "mrcnn"
  stats, result = _run(config, str(tmp_path / "results"))
  assert stats.masks == "mrcnn" and stats.pred_nocs is None  # no GT pairing of detections
  # The file's pred_* detections (laptop 0.9, bowl 0.8; the 10-pixel one skipped), not the GT.
  np.testing.assert_array_equal(result["pred_class_ids"], [6, 2])
  np.testing.assert_allclose(result["pred_scores"], [0.9, 0.8])
  assert (stats.instances, stats.skipped) == (2, 1)
  np.testing.assert_array_equal(result["gt_class_ids"], [2, 6])
  with pytest.warns(UserWarning, match="no GT instance"):  # 2 of 6 classes in the fixture
    metrics = results_io.evaluate_folder(str(tmp_path / "results"), dataset="nocs")
  assert metrics.class_names[0] == "bottle"  # the NOCS protocol scored the written file


def test_gt_masks_stay_an_option(root, tmp_path):
  stats, result = _run(_real275(root, test_masks="gt"), str(tmp_path / "results"))
  assert stats.masks == "gt" and stats.pred_nocs.shape == (2, 768, 3)
  np.testing.assert_array_equal(result["pred_class_ids"], [2, 6])  # the GT instances, in order
  np.testing.assert_array_equal(result["pred_scores"], [1, 1])


def test_gt_masks_flag_contradicting_the_source_raises(root, tmp_path):
  config = _real275(root)
  with pytest.raises(ValueError, match="reads 'mrcnn' masks"):
    runner.write_results(
      StubPredictor(config), datasets.test_source(config), str(tmp_path), gt_masks=True
    )


def test_results_folder_is_a_config_field(root):
  with pytest.raises(FileNotFoundError, match="segmentation_results/REAL275"):
    datasets.test_source(_real275(root, test_results="REAL275"))


def test_housecat6d_protocol_uses_gt_masks():
  config = housecat6d.get_config()
  assert config.data.test_masks == "gt"
  config.data.test_masks = "mrcnn"
  with pytest.raises(ValueError, match="HouseCat6D is evaluated on its GT instance masks"):
    datasets.test_source(config)


def test_the_output_folder_is_this_runs_alone_and_its_manifest_says_so(root, tmp_path):
  """Stale pickles of an earlier run are removed; manifest.json lists what was written, and an
  interrupted run's manifest says it did not finish (eval/manifest.py)."""
  from sphere_jax.eval import manifest

  out = tmp_path / "results"
  os.makedirs(out / "scene_9")
  for stale in ("results_old_0001.pkl", "scene_9/0005.pkl"):
    (out / stale).write_bytes(pickle.dumps({"stale": True}))
  stats, _ = _run(_real275(root), str(out))
  assert stats.removed == 2
  assert manifest.result_files(str(out)) == ["results_test_scene_1_0000.pkl"]
  check = manifest.check_folder(str(out))
  assert check.problems == [] and check.manifest["files"] == ["results_test_scene_1_0000.pkl"]
  assert check.manifest["complete"] and check.manifest["writer"] == "evaluate.py"

  class Interrupted:
    masks = "mrcnn"

    def __len__(self):
      return 3

    def __getitem__(self, i):
      raise KeyboardInterrupt

  with pytest.raises(KeyboardInterrupt):
    runner.write_results(StubPredictor(_real275(root)), Interrupted(), str(out), progress=False)
  (problem,) = manifest.check_folder(str(out)).problems
  assert problem.startswith("the evaluate.py run that writes it did not finish: 0 of the 3 ")
