"""Tests of sphere_jax/inference/predictor.py: checkpoint loading, predict(), the pose plumbing."""

import itertools
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest
import train_worker

from sphere_jax import inference
from sphere_jax.data import datasets, eval_sampling
from sphere_jax.data.formats import detections
from sphere_jax.models import build, functional


@pytest.fixture(scope="module")
def base(tmp_path_factory):
  base = str(tmp_path_factory.getbasetemp())
  train_worker.synthetic_root(base)
  return base


def _is_rotation(r: np.ndarray) -> bool:
  return np.allclose(r @ r.T, np.eye(3), atol=1e-4) and np.isclose(np.linalg.det(r), 1, atol=1e-4)


def test_predictor_from_checkpoint_predicts_poses(base):
  workdir = train_worker.trained_workdir(base)
  predictor = inference.Predictor.from_checkpoint(workdir)
  assert predictor.config.model.width == 32  # the workdir's own config.json
  image = datasets.test_source(predictor.config)[0]
  masks = np.concatenate([image.masks, np.zeros((1, *image.depth.shape), bool)])
  masks[-1, :3, :4] = True  # 12 pixels: too few for a pose
  class_ids = np.concatenate([image.class_ids, [0]])
  poses = predictor.predict(image.rgb, image.depth, image.intrinsics, masks, class_ids)
  assert len(poses) == len(masks) and poses[-1] is None
  m = build.grid(predictor.config.model).num_cells
  for j, pose in enumerate(poses[:-1]):
    assert pose is not None, f"mask {j}"
    assert _is_rotation(pose.rotation)
    assert pose.translation.shape == pose.size.shape == (3,)
    assert pose.nocs.shape == (m, 3) and 0 <= pose.inlier_ratio <= 1
    assert np.all(np.isfinite(pose.translation)) and np.all(np.isfinite(pose.size))
    # The translation is the centroid of the masked points plus the t/s net's offset (the
    # untrained net moves it by centimetres, not metres).
    ys, xs = np.nonzero(masks[j] & (image.depth > 0))
    z = image.depth[ys, xs]
    assert abs(pose.translation[2] - z.mean()) < 0.5
  # An instance's pose is a function of its own inputs: posed alone, or after the others, it
  # comes out the same (sampling and RANSAC are keyed by the instance, not its position).
  alone = predictor.predict(image.rgb, image.depth, image.intrinsics, masks[-2:-1], [class_ids[-2]])
  # (Not the rotation: this barely trained model's RANSAC finds no inliers, and its fallback
  # fit is ill-conditioned, so the last bits that change with the batch size change it.)
  for name in ("translation", "size", "nocs"):
    a, b = getattr(alone[0], name), getattr(poses[-2], name)
    np.testing.assert_allclose(a, b, atol=1e-5, rtol=0, err_msg=name)


def test_checkpoint_of_another_config_is_a_clear_error(base):
  workdir = train_worker.trained_workdir(base)
  config = train_worker.tiny_config(train_worker.synthetic_root(base))
  config.model.width = 16
  with pytest.raises(ValueError, match=r"checkpoints/8 does not match this config's model"):
    inference.Predictor.from_checkpoint(workdir, config=config)
  with pytest.raises(FileNotFoundError, match="config.json"):
    inference.Predictor.from_checkpoint(os.path.join(base, "no_such_workdir"))


# Every permutation of (0.1, 0.2, 0.3) m: one box per class, all with the same diagonal.
SIZES = np.array(list(itertools.permutations((0.1, 0.2, 0.3))), np.float32)
OFFSET = np.array([0.01, -0.02, 0.03], np.float32)  # the fake t/s net's centre offset


class _FakeRotationNet:
  """Returns R0^T A (exact NOCS of rotation R0) if its points are (p - t_hat) / ||s_hat||."""

  def __init__(self, anchors, rotation):
    self.anchors = jnp.asarray(anchors, jnp.float32)
    self.rotation = jnp.asarray(rotation, jnp.float32)

  def __call__(self, points, rgb, pixel_index, image, category):
    # t_hat = centroid + OFFSET, so the normalised points average to -OFFSET / ||s_hat||.
    mean = jnp.mean(points, axis=1)
    ok = jnp.all(jnp.abs(mean + OFFSET / np.linalg.norm(SIZES[0])) < 1e-5, axis=-1)
    nocs = jnp.einsum("mi,ij->mj", self.anchors, self.rotation)  # rows R0^T a
    return jnp.where(ok[:, None, None], nocs, self.anchors)


class _FakeModel:
  def __init__(self, anchors, rotation):
    self.rotation = _FakeRotationNet(anchors, rotation)

  def eval(self):
    pass

  def ts(self, points, rgb, category):
    # Fed points centred at their centroid (else NaN); answers OFFSET and the class's size.
    centred = jnp.all(jnp.abs(jnp.mean(points, axis=1)) < 1e-5, axis=-1)
    t = jnp.where(centred[:, None], OFFSET, jnp.nan)
    return t, jnp.asarray(SIZES)[category]


def test_predict_plumbing_recovers_an_exact_pose(base, monkeypatch):
  config = train_worker.tiny_config(train_worker.synthetic_root(base))
  config.eval.batch_size = 2  # 3 instances: two batches, the second padded
  q, r = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))
  r0 = q * np.sign(np.diag(r)) * np.sign(np.linalg.det(q * np.sign(np.diag(r))))  # in SO(3)
  anchors = build.grid(config.model).anchors
  monkeypatch.setattr(functional, "merge_model", lambda *args: _FakeModel(anchors, r0))
  predictor = inference.Predictor(config, None, {}, {}, {})

  h, w = 120, 160
  intrinsics = (150.0, 160.0, 80.0, 60.0)
  depth = np.zeros((h, w), np.float32)
  masks = np.zeros((4, h, w), bool)
  boxes = ((10, 10, 40, 50), (50, 60, 100, 120), (0, 0, 3, 5), (70, 5, 110, 45))
  depths = (0.6, 0.9, 0.5, 1.2)
  for mask, (y1, x1, y2, x2), z in zip(masks, boxes, depths):
    mask[y1:y2, x1:x2] = True
    depth[y1:y2, x1:x2] = z
  class_ids = np.array([1, 4, 0, 5])
  rgb = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
  poses = predictor.predict(rgb, depth, intrinsics, masks, class_ids)

  assert poses[2] is None  # 15 pixels
  fx, fy, cx, cy = intrinsics
  for j in (0, 1, 3):
    pose, (y1, x1, y2, x2), z = poses[j], boxes[j], depths[j]
    np.testing.assert_allclose(pose.rotation, r0, atol=1e-4, err_msg=f"mask {j}")
    assert pose.inlier_ratio == 1.0
    np.testing.assert_array_equal(pose.size, SIZES[class_ids[j]])
    # The points' centroid lies on the mask's plane z and inside its back-projected box.
    centroid = pose.translation - OFFSET
    np.testing.assert_allclose(centroid[2], z, rtol=1e-6)
    assert (x1 - cx) * z / fx <= centroid[0] <= (x2 - 1 - cx) * z / fx
    assert (y1 - cy) * z / fy <= centroid[1] <= (y2 - 1 - cy) * z / fy

  # The result-pickle encoding: 3x3 = R ||s||, translation in the last column, scales s / ||s||.
  rts, scales = inference.pose_matrices(
    inference.PosePrediction(*(np.stack([f, f]) for f in poses[0]))
  )
  norm = np.linalg.norm(SIZES[1])
  np.testing.assert_allclose(rts[0, :3, :3], poses[0].rotation * norm, rtol=1e-6)
  np.testing.assert_allclose(rts[0, :3, 3], poses[0].translation)
  np.testing.assert_array_equal(rts[0, 3], [0, 0, 0, 1])
  np.testing.assert_allclose(scales[0], SIZES[1] / norm, rtol=1e-6)


def test_predict_rejects_bad_images(base, monkeypatch):
  config = train_worker.tiny_config(train_worker.synthetic_root(base))
  predictor = inference.Predictor(config, None, {}, {}, {})
  depth, masks = np.ones((8, 8), np.float32), np.ones((1, 8, 8), bool)
  with pytest.raises(ValueError, match="rgb must be"):
    predictor.predict(np.zeros((8, 8, 3), np.float32), depth, (1, 1, 4, 4), masks, [0])
  with pytest.raises(ValueError, match="must match the image"):
    predictor.predict(np.zeros((8, 9, 3), np.uint8), depth, (1, 1, 4, 4), masks, [0])


def _fake_predictor(base, monkeypatch):
  config = train_worker.tiny_config(train_worker.synthetic_root(base))
  config.eval.batch_size = 2
  anchors = build.grid(config.model).anchors
  monkeypatch.setattr(functional, "merge_model", lambda *a: _FakeModel(anchors, np.eye(3)))
  return inference.Predictor(config, None, {}, {}, {})


def test_predict_millimetre_and_non_finite_depth(base, monkeypatch):
  predictor = _fake_predictor(base, monkeypatch)
  h, w = 40, 50
  rgb = np.zeros((h, w, 3), np.uint8)
  masks = np.zeros((2, h, w), bool)
  masks[0, 5:25, 5:30], masks[1, 20:38, 25:48] = True, True
  ys, xs = np.mgrid[:h, :w]
  depth = (0.5 + 0.004 * ys + 0.002 * xs).astype(np.float32)  # a slanted plane, metres
  args = dict(intrinsics=(60.0, 61.0, 25.0, 20.0), masks=masks, class_ids=[1, 4])
  metres = predictor.predict(rgb, depth, **args)
  # Raw uint16 millimetres: refused, or scaled by depth_scale to the same poses.
  millimetres = np.round(depth * 1000).astype(np.uint16)
  with pytest.raises(ValueError, match=r"depth \* depth_scale \(1\): the masked objects lie "
                     r"6\d\d m away \(median\), farther than 10\.0 m: is depth_scale"):
    predictor.predict(rgb, millimetres, **args)
  # Other wrong units: metres read as millimetres, millimetres at 1e-4 m (objects at 6 cm) or
  # 0.02 m per unit (at 13 m), a -z depth. Each is refused naming depth_scale, none posed (a
  # unit error that keeps the objects within 0.1..10 m cannot be told by plausibility).
  for stored, scale, why in (
    (depth, 0.001, r"0\.000\d+ m away \(median\), nearer than 0\.1 m"),
    (millimetres, 1e-4, r"0\.06\d+ m away \(median\), nearer than 0\.1 m"),
    (millimetres, 0.02, r"12\.\d m away \(median\), farther than 10\.0 m"),
    (-depth, 1.0, r"negative \(the objects would be behind the camera"),
  ):
    with pytest.raises(ValueError, match=rf"depth_scale \({scale:g}\): .*{why}.*is depth_scale"):
      predictor.predict(rgb, stored, depth_scale=scale, **args)
  scaled = predictor.predict(rgb, millimetres, depth_scale=0.001, **args)
  for a, b in zip(metres, scaled):
    np.testing.assert_allclose(a.translation, b.translation, rtol=1e-5)
  # inf / NaN / negative pixels under a mask are dropped like zeros.
  broken, zeroed = depth.copy(), depth.copy()
  bad = (ys % 3 == 0) & (xs % 4 == 1)
  broken[bad & (xs < 20)], broken[bad & (xs >= 20) & (xs < 35)] = np.inf, np.nan
  broken[bad & (xs >= 35)] = -1.0
  zeroed[bad] = 0.0
  for a, b in zip(predictor.predict(rgb, broken, **args), predictor.predict(rgb, zeroed, **args)):
    assert np.all(np.isfinite(a.translation)) and np.all(np.isfinite(a.size))
    np.testing.assert_array_equal(a.translation, b.translation)
    np.testing.assert_array_equal(a.size, b.size)
    np.testing.assert_array_equal(a.rotation, b.rotation)


def test_predict_names_the_bad_argument(base):
  config = train_worker.tiny_config(train_worker.synthetic_root(base))
  predictor = inference.Predictor(config, None, {}, {}, {})
  rgb, depth = np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32)
  masks = np.ones((2, 8, 8), bool)
  for k in ((0, 0, 4, 4), (np.nan, 1, 4, 4), (-5, 5, 4, 4), (1, 1, np.inf, 4), np.eye(3)):
    with pytest.raises(ValueError, match=r"intrinsics must be \(fx, fy, cx, cy\)"):
      predictor.predict(rgb, depth, k, masks, [0, 1])
  with pytest.raises(ValueError, match=r"class_ids has shape \(1,\) but masks has 2 instances"):
    predictor.predict(rgb, depth, (1, 1, 4, 4), masks, [0])
  with pytest.raises(ValueError, match=r"class_ids must be integers in 0\.\.5"):
    predictor.predict(rgb, depth, (1, 1, 4, 4), masks, [0, 6])
  with pytest.raises(ValueError, match=r"masks must be \(num_instances, H, W\).*mask\[None\]"):
    predictor.predict(rgb, depth, (1, 1, 4, 4), masks[0], [0])
  with pytest.raises(ValueError, match="symmetric has shape"):
    predictor.predict(rgb, depth, (1, 1, 4, 4), masks, [0, 1], symmetric=[True])
  with pytest.raises(ValueError, match="depth_scale must be a positive number"):
    predictor.predict(rgb, depth, (1, 1, 4, 4), masks, [0, 1], depth_scale=0.0)


def test_evaluate_workdir_writes_results_report_and_overlays(base, tmp_path):
  """`evaluate.py --workdir`: one result pickle per test image, scored, reported, drawn."""
  import pickle

  from sphere_jax.cli import evaluate

  workdir = train_worker.trained_workdir(base)
  out = str(tmp_path / "eval")
  files = evaluate.evaluate_workdir(workdir, None, out, None, None, 2)
  source = datasets.test_source(inference.Predictor.from_checkpoint(workdir).config)
  names = sorted(os.listdir(os.path.join(out, "results")))
  assert names.pop(names.index("manifest.json")) == "manifest.json"  # the folder's own list
  assert names == sorted(source[i].name for i in range(len(source)))
  with open(os.path.join(out, "results", "manifest.json")) as f:
    assert json.load(f)["files"] == names  # complete, every image listed
  with open(os.path.join(out, "results", names[0]), "rb") as f:
    result = pickle.load(f)
  image = source[[source[i].name for i in range(len(source))].index(names[0])]
  np.testing.assert_array_equal(result["gt_RTs"], image.gt_RTs)  # ground truth copied through
  assert result["pred_RTs"].shape == (int(image.valid.sum()), 4, 4)
  # predict() on the same detections (masks and the detection file's boxes) samples and seeds
  # exactly what evaluate's runner did, so their poses agree. (Translation and size: the
  # rotation of this 8-step model comes from RANSAC without inliers, an ill-conditioned fit that
  # differs in the last bits between batch sizes.)
  keep = image.valid
  predictor = inference.Predictor.from_checkpoint(workdir)
  seen = []
  original = predictor.predict_samples
  predictor.predict_samples = lambda samples: seen.append(samples) or original(samples)
  args = (image.rgb, image.depth, image.intrinsics, image.masks[keep], image.class_ids[keep])
  poses = predictor.predict(*args, symmetric=image.symmetric[keep], bboxes=image.bboxes[keep])
  rts, scales = inference.pose_matrices(
    inference.PosePrediction(*(np.stack(f) for f in zip(*poses)))
  )
  np.testing.assert_allclose(rts[:, :3, 3], result["pred_RTs"][:, :3, 3], atol=1e-5, rtol=0)
  np.testing.assert_allclose(scales, result["pred_scales"], atol=1e-5, rtol=0)
  records = [detections.detection_record(image, int(j)) for j in np.flatnonzero(keep)]
  for record, sample in zip(records, seen[0]):
    want = eval_sampling.sample_for_eval(record, predictor.num_points, predictor.crop_size, 0)
    for name, x, y in zip(want._fields, want, sample):
      np.testing.assert_array_equal(x, y, err_msg=name)
    assert eval_sampling.ransac_seed(want, 0) == eval_sampling.ransac_seed(sample, 0)
  for path in (files.metrics_json, files.table, files.curves, files.nocs_errors):
    assert os.path.getsize(path) > 0
  assert sorted(os.listdir(os.path.join(out, "overlays"))) == ["pose_0000.png", "pose_0001.png"]


def test_instances_run_in_bucket_sizes_and_do_not_recompile(base, monkeypatch):
  predictor = _fake_predictor(base, monkeypatch)  # eval.batch_size 2: buckets 1, 2
  predictor.batch_size = 4
  assert inference.bucket_sizes(4) == (1, 2, 4) and inference.bucket_sizes(48)[-2:] == (32, 48)
  h, w = 40, 60
  rgb, depth = np.zeros((h, w, 3), np.uint8), np.full((h, w), 0.7, np.float32)
  masks = np.zeros((4, h, w), bool)
  for j in range(4):
    masks[j, 5:25, 3 + 14 * j : 15 + 14 * j] = True
  args = dict(intrinsics=(60.0, 61.0, 30.0, 20.0))
  for count in (3, 1, 2, 4, 3, 1, 2):
    predictor.predict(rgb, depth, masks=masks[:count], class_ids=np.zeros(count, int), **args)
  # One executable per bucket (1, 2, 4), however many images: not one per instance count, and
  # a single instance does not run padded to the full batch.
  assert predictor._infer._cache_size() == 3


def _quick_workdir(tmp_path, config, opt_state=None):
  """A workdir with one checkpoint as the training loop writes it (no training)."""
  from sphere_jax.config import write_config
  from sphere_jax.train import checkpoint as ckpt_lib
  from sphere_jax.train import state as state_lib

  workdir = str(tmp_path / "run")
  _, state, _ = state_lib.create_train_state(config, state_lib.build_model(config))
  if opt_state is not None:
    state = state.replace(opt_state=opt_state)
  checkpointer = ckpt_lib.Checkpointer(f"{workdir}/checkpoints", every=1, keep=1, with_data=False)
  checkpointer.save(3, state, force=True)
  checkpointer.close()
  write_config(config, workdir)
  return workdir, state


def test_from_checkpoint_restores_the_weights_alone(base, tmp_path):
  import jax

  config = train_worker.tiny_config(train_worker.synthetic_root(base))
  # A checkpoint whose optimizer state is not Adam's: the weights still restore, since only
  # params, frozen and batch_stats are read (restoring a whole TrainState would not fit).
  workdir, state = _quick_workdir(tmp_path, config, opt_state={"other": jnp.zeros(7)})
  predictor = inference.Predictor.from_checkpoint(workdir)
  want = jax.tree.leaves((state.params, state.frozen, state.batch_stats))
  got = jax.tree.leaves(predictor.weights)
  assert len(got) == len(want)
  for a, b in zip(got, want):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # A model whose weights sit under other names (the stacked encoder layers instead of
  # layers/0, ...) is refused by name: a partial restore would leave them unset.
  other = config.copy_and_resolve_references()
  other.model.scan_layers = not other.model.get("scan_layers", True)
  with pytest.raises(ValueError, match=r"checkpoints/3 does not match .* weights of the model"):
    inference.Predictor.from_checkpoint(workdir, config=other)


def test_inference_needs_nothing_of_the_training_code():
  """No sphere_jax.train module behind inference or the runner; and neither Flax nor orbax
  behind `import sphere_jax.inference` (an exported model starts without them)."""
  import subprocess
  import sys

  code = (
    "import sys, sphere_jax.inference\n"
    "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'flax', 'orbax'})\n"
    "import sphere_jax.eval.runner\n"
    "print(heavy, sorted(m for m in sys.modules if m.startswith('sphere_jax.train')))"
  )
  done = subprocess.run(
    [sys.executable, "-c", code], capture_output=True, text=True, cwd=train_worker.REPO_ROOT
  )
  assert done.returncode == 0, done.stderr
  assert done.stdout.strip().splitlines()[-1] == "[] []"


def test_evaluate_takes_the_workdir_alone_and_overrides_its_fields(base, tmp_path, capsys):
  """`evaluate.py --workdir W --config.a.b=V`: the workdir's config.json with V laid over it."""
  from sphere_jax.cli import evaluate

  workdir = train_worker.trained_workdir(base)
  out = str(tmp_path / "eval")
  argv = ["--workdir", workdir, "--max_images=1", "--overlays=0", "--out", out]
  assert evaluate.main([*argv, "--config.eval.batch_size=1"]) == 0
  results = sorted(os.listdir(os.path.join(out, "results")))
  assert results == ["manifest.json", "results_val_00000_0000.pkl"]  # --max_images=1
  with pytest.raises(ValueError, match=r"--config\.eval\.batch_sise=1: no config field"):
    evaluate.main([*argv, "--config.eval.batch_sise=1"])
  with pytest.raises(ValueError, match=r"eval\.batch_size=0: expected a positive integer"):
    evaluate.main([*argv, "--config.eval.batch_size=0"])
