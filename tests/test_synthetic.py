"""Tests of the synthetic CAMERA25-layout generator (sphere_jax.synthetic), dataset level.

Oracles: the NOCS loaders' own decoding (BGR -> RGB, /255, z -> 1 - z) and back-projection,
an independent float64 Umeyama fit (what DPDN's CAMERA preprocessing does), and the files of a
generated root read back as the loaders read them. The generator's modules have their own files:
tests/test_synthetic_{shapes,raster,labels,noise,hard}.py.
"""

import hashlib
import json
import os
import pickle

import cv2
import numpy as np
import pytest
from synthetic_files import MODELS, SEED, read_image_files

from sphere_jax.synthetic import dataset, labels, raster, scene, shapes

FX, FY, CX, CY = 577.5, 577.5, 319.5, 239.5
NUM_TRAIN, NUM_TEST = 4, 2


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  out = str(tmp_path_factory.mktemp("synthetic") / "one_worker")
  dataset.generate(
    out, NUM_TRAIN, NUM_TEST, seed=SEED, workers=1, train_models=MODELS, val_models=2
  )
  return out


def _prefixes(root):
  keys = []
  for name in ("train_list_all.txt", "val_list_all.txt"):
    with open(os.path.join(root, "camera", name)) as f:
      keys += f.read().split()
  return [os.path.join(root, "camera", k) for k in keys]


def _decode_coord(coord):
  nocs = coord[..., ::-1].astype(np.float64) / 255.0  # the loaders' decoding
  nocs[..., 2] = 1.0 - nocs[..., 2]
  return nocs


def _backproject(depth_mm, rows, cols):
  z = depth_mm[rows, cols].astype(np.float64) / 1000.0
  return np.stack([(cols - CX) * z / FX, (rows - CY) * z / FY, z], -1)


def _umeyama(src, dst):
  """Similarity (s, R, t) minimising |dst - (s R src + t)|^2 (Umeyama 1991), float64."""
  mu_s, mu_d = src.mean(0), dst.mean(0)
  a, b = src - mu_s, dst - mu_d
  u, d, vt = np.linalg.svd(b.T @ a / len(src))
  e = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
  r = u @ e @ vt
  s = np.trace(np.diag(d) @ e) / a.var(0).sum()
  return s, r, mu_d - s * r @ mu_s


def test_layout_and_formats(root):
  prefixes = _prefixes(root)
  assert len(prefixes) == NUM_TRAIN + NUM_TEST
  assert prefixes[0].endswith(os.path.join("camera", "train", "00000", "0000"))
  with open(os.path.join(root, "camera", "train_list.txt")) as f:
    assert set(f.read().split()) <= {f"train/00000/{i:04d}" for i in range(NUM_TRAIN)}
  for prefix in prefixes:
    color, depth, mask, coord, label = read_image_files(prefix)
    assert color.shape == (480, 640, 3) and color.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.uint16
    assert mask.shape == (480, 640, 3) and mask.dtype == np.uint8
    assert (mask[..., 0] == mask[..., 2]).all() and (mask[..., 1] == mask[..., 2]).all()
    assert coord.shape == (480, 640, 3) and coord.dtype == np.uint8
    assert (coord[mask[..., 2] == 255] == 0).all()
    with open(prefix + "_meta.txt") as f:
      meta = [line.split() for line in f]
    ids = {int(m[0]) for m in meta}
    assert set(np.unique(mask[..., 2])) - {255} <= ids
    for _, cls_id, synset, model_id in meta:
      assert synset == shapes.SYNSETS[int(cls_id) - 1] and model_id.startswith(f"syn{SEED}_")
    assert set(label) >= {
      "class_ids",
      "bboxes",
      "scales",
      "sizes",
      "rotations",
      "translations",
      "instance_ids",
      "model_list",
    }
    n = len(label["instance_ids"])
    assert n >= 1
    assert label["bboxes"].dtype == np.int32 and label["bboxes"].shape == (n, 4)
    assert label["scales"].dtype == np.float32 and label["scales"].shape == (n,)
    assert label["sizes"].dtype == np.float32 and label["sizes"].shape == (n, 3)
    assert label["rotations"].dtype == np.float32 and label["rotations"].shape == (n, 3, 3)
    assert label["translations"].dtype == np.float32 and label["translations"].shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(label["sizes"], axis=1), 1.0, atol=1e-5)
    for k, inst_id in enumerate(label["instance_ids"]):
      m = mask[..., 2] == inst_id
      assert np.count_nonzero(m & (depth > 0)) >= labels.MIN_PIXELS
      rows, cols = np.nonzero(m)
      assert list(label["bboxes"][k]) == [rows.min(), cols.min(), rows.max() + 1, cols.max() + 1]
      assert 1 <= label["class_ids"][k] <= 6
  with open(os.path.join(root, "obj_models", "camera_train.pkl"), "rb") as f:
    models = pickle.load(f)
  assert len(models) == 6 * MODELS
  for points in models.values():
    assert points.shape == (1024, 3) and points.dtype == np.float32
    span = points.max(0) - points.min(0)
    assert np.linalg.norm(span) <= 1.0 + 1e-6 and np.abs(points).max() <= 0.5 + 1e-6
  with open(os.path.join(root, "synthetic_info.json")) as f:
    info = json.load(f)
  assert info["num_images"] == {"train": NUM_TRAIN, "val": NUM_TEST} and info["seed"] == SEED


def test_pose_consistency_against_files(root):
  """Depth back-projection vs scale R (nocs - 0.5) + t with the decoded 8-bit NOCS, and an
  independent Umeyama fit of the label pose."""
  checked = 0
  for prefix in _prefixes(root):
    _, depth, mask, coord, label = read_image_files(prefix)
    nocs = _decode_coord(coord)
    for k, inst_id in enumerate(label["instance_ids"]):
      rows, cols = np.nonzero((mask[..., 2] == inst_id) & (depth > 0))
      p = _backproject(depth, rows, cols)
      s, r, t = (
        label[key][k].astype(np.float64) for key in ("scales", "rotations", "translations")
      )
      q = s * (nocs[rows, cols] - 0.5) @ r.T + t
      err = np.median(np.linalg.norm(p - q, axis=1))
      # 8-bit NOCS: each coordinate off by <= 0.5/255, i.e. <= s sqrt(3) / 510 metres; depth
      # rounding to 1 mm adds <= 0.5 mm along the ray.
      assert err < s * np.sqrt(3) / 510 + 0.0005, (prefix, inst_id, err)
      # The box (scale * sizes about the pose) contains the points, up to the same bounds.
      v = (p - t) @ r / s
      tol = (0.001 / s) + 1 / 255
      assert np.all(np.abs(v) <= label["sizes"][k] / 2 + tol), prefix
      if len(rows) >= 300:
        s_fit, r_fit, t_fit = _umeyama(nocs[rows, cols] - 0.5, p)
        angle = np.degrees(np.arccos(np.clip((np.trace(r_fit.T @ r) - 1) / 2, -1, 1)))
        assert angle < 1.0 and abs(s_fit / s - 1) < 0.01, (prefix, angle, s_fit, s)
        assert np.linalg.norm(t_fit - t) < 0.003
        checked += 1
  assert checked >= 3


def test_pose_consistency_unquantised():
  """With the renderer's float NOCS the only error left is the 1 mm depth rounding."""
  errors = []
  for index in range(3):
    frame, ann, _ = dataset.render_image(SEED, "train", index, MODELS)
    for k, inst_id in enumerate(ann.instance_ids):
      rows, cols = np.nonzero((frame.mask == inst_id) & (frame.depth > 0))
      p = _backproject(frame.depth, rows, cols)
      s, r, t = (x[k].astype(np.float64) for x in (ann.scales, ann.rotations, ann.translations))
      q = s * (frame.nocs[rows, cols] - 0.5) @ r.T + t
      errors.append(np.median(np.linalg.norm(p - q, axis=1)))
  assert len(errors) >= 3
  assert max(errors) < 0.001, errors
  assert max(errors) < 0.0004  # half-millimetre rounding: median ~0.25 mm


def test_nocs_lies_on_the_exported_model(root):
  """The decoded NOCS of every labelled instance lies on its obj_models point cloud."""
  with open(os.path.join(root, "obj_models", "camera_train.pkl"), "rb") as f:
    models = pickle.load(f)
  for prefix in _prefixes(root)[:NUM_TRAIN]:
    _, depth, mask, coord, label = read_image_files(prefix)
    nocs = _decode_coord(coord)
    for inst_id, name in zip(label["instance_ids"], label["model_list"]):
      v = nocs[mask[..., 2] == inst_id] - 0.5
      v = v[:: max(1, len(v) // 400)]
      d = np.sqrt(((v[:, None, :] - models[name][None]) ** 2).sum(-1)).min(1)
      assert np.median(d) < 0.03, (prefix, name, np.median(d))


def test_determinism_independent_of_workers(root, tmp_path):
  out = str(tmp_path / "two_workers")
  dataset.generate(
    out, NUM_TRAIN, NUM_TEST, seed=SEED, workers=2, train_models=MODELS, val_models=2
  )

  def digests(base):
    result = {}
    for dirpath, _, files in os.walk(base):
      for name in files:
        path = os.path.join(dirpath, name)
        with open(path, "rb") as f:
          result[os.path.relpath(path, base)] = hashlib.sha256(f.read()).hexdigest()
    return result

  a, b = digests(root), digests(out)
  assert len(a) > 6 * (NUM_TRAIN + NUM_TEST) and a == b
  other, _, _ = dataset.render_image(SEED + 1, "train", 0, MODELS)
  with open(os.path.join(root, "camera", "train", "00000", "0000_color.png"), "rb") as f:
    assert cv2.imdecode(np.frombuffer(f.read(), np.uint8), 1)[..., ::-1].tobytes() != (
      other.rgb.tobytes()
    )


def test_segmentation_results(root):
  seg_dir = os.path.join(root, "segmentation_results", "CAMERA25")
  assert sorted(os.listdir(seg_dir)) == [f"results_val_00000_{i:04d}.pkl" for i in range(NUM_TEST)]
  for i in range(NUM_TEST):
    with open(os.path.join(seg_dir, f"results_val_00000_{i:04d}.pkl"), "rb") as f:
      res = pickle.load(f)
    assert res["image_path"] == f"data/camera/val/00000/{i:04d}"
    _, _, mask, _, label = read_image_files(os.path.join(root, res["image_path"][5:]))
    m = len(label["instance_ids"])
    assert res["gt_class_ids"].shape == (m,) and list(res["gt_class_ids"]) == label["class_ids"]
    assert res["gt_bboxes"].shape == (m, 4) and res["gt_RTs"].shape == (m, 4, 4)
    assert res["gt_scales"].shape == (m, 3) and res["gt_handle_visibility"].shape == (m,)
    assert set(res["gt_handle_visibility"]) <= {0, 1}
    assert res["pred_masks"].shape == (480, 640, m) and res["pred_masks"].dtype == bool
    np.testing.assert_array_equal(res["pred_class_ids"], res["gt_class_ids"])
    np.testing.assert_array_equal(res["pred_bboxes"], label["bboxes"])
    np.testing.assert_array_equal(res["pred_scores"], np.ones(m))
    for k, inst_id in enumerate(label["instance_ids"]):
      np.testing.assert_array_equal(res["pred_masks"][..., k], mask[..., 2] == inst_id)
      rt = res["gt_RTs"][k]
      s = np.cbrt(np.linalg.det(rt[:3, :3]))
      np.testing.assert_allclose(s, label["scales"][k], rtol=1e-5)
      np.testing.assert_allclose(rt[:3, :3] / s, label["rotations"][k], atol=1e-5)
      np.testing.assert_allclose(rt[:3, 3], label["translations"][k], atol=1e-6)
      np.testing.assert_array_equal(rt[3], [0, 0, 0, 1])


def test_bad_arguments_raise():
  with pytest.raises(ValueError, match="split"):
    scene.sample_frame(0, "test", 0, 2)
  with pytest.raises(ValueError, match="num_train"):
    dataset.generate("/nonexistent", -1, 0)
  with pytest.raises(ValueError, match="triangles"):
    raster.rasterize(np.zeros((4, 3)), raster.CAMERA25)
