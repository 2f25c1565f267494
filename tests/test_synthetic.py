"""Tests of the synthetic CAMERA25-layout generator (sphere_jax.data.synthetic).

Oracles: the NOCS loaders' own decoding (BGR -> RGB, /255, z -> 1 - z) and back-projection,
an independent float64 Umeyama fit (what DPDN's CAMERA preprocessing does), brute-force
per-pixel point-in-triangle tests, and mesh geometry measured directly. The hard split:
binomial / sample-std statistics of the depth corruption on hand-made depth maps, analytic
grazing angles of a tilted plane, and mask IoUs measured against the GT masks on disk.
"""

import hashlib
import json
import os
import pickle

import cv2
import numpy as np
import pytest

from sphere_jax.data.synthetic import __main__ as synthetic_cli
from sphere_jax.data.synthetic import dataset, labels, raster, render, scene, shapes, writer
from sphere_jax.data.synthetic import hard as hard_lib
from sphere_jax.data.synthetic import mesh as mesh_lib

FX, FY, CX, CY = 577.5, 577.5, 319.5, 239.5
SEED = 11
NUM_TRAIN, NUM_TEST, MODELS = 4, 2, 3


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


def _read(prefix):
  color = cv2.imread(prefix + "_color.png", cv2.IMREAD_UNCHANGED)
  depth = cv2.imread(prefix + "_depth.png", cv2.IMREAD_UNCHANGED)
  mask = cv2.imread(prefix + "_mask.png", cv2.IMREAD_UNCHANGED)
  coord = cv2.imread(prefix + "_coord.png", cv2.IMREAD_UNCHANGED)
  with open(prefix + "_label.pkl", "rb") as f:
    label = pickle.load(f)
  return color, depth, mask, coord, label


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
    color, depth, mask, coord, label = _read(prefix)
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
    _, depth, mask, coord, label = _read(prefix)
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
    _, depth, mask, coord, label = _read(prefix)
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
    _, _, mask, _, label = _read(os.path.join(root, res["image_path"][5:]))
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


def _part_vertices(model, part):
  return model.mesh.vertices[np.unique(model.mesh.faces[model.mesh.parts == part])]


def test_canonical_frames_and_shape_variation():
  handle_reach, lid_angles, lens_lengths, neck_ratios = [], [], [], []
  for index in range(6):
    models = [shapes.build_model(0, "train", c, index) for c in range(6)]
    for m in models:  # the tight box is centred with diagonal 1
      lo, hi = m.mesh.vertices.min(0), m.mesh.vertices.max(0)
      np.testing.assert_allclose(lo + hi, 0.0, atol=1e-12)
      np.testing.assert_allclose(np.linalg.norm(hi - lo), 1.0, atol=1e-12)
    bottle, _, camera, _, laptop, mug = models
    assert _part_vertices(bottle, 1)[:, 1].min() > 0.2 or not (bottle.mesh.parts == 1).any()
    handle = _part_vertices(mug, shapes.MUG_HANDLE_PART)
    assert handle[:, 0].mean() > 0.15 and abs(handle[:, 2].mean()) < 1e-9  # at +x, in z = 0
    assert _part_vertices(camera, 2)[:, 2].min() > 0.0  # lens glass in front (+z)
    assert _part_vertices(laptop, 3)[:, 2].mean() > 0.0  # touchpad in front (+z) ...
    screen = _part_vertices(laptop, 2)
    assert screen[:, 2].mean() < 0.0 and screen[:, 1].mean() > 0.0  # ... screen up at the back
    body = _part_vertices(mug, 0)
    handle_reach.append(handle[:, 0].max() - body[:, 0].max())
    # Lid angle from the screen plane: its direction of steepest ascent in the yz-plane.
    _, _, vt = np.linalg.svd(screen[:, 1:] - screen[:, 1:].mean(0))
    up = vt[0] * np.sign(vt[0][0])
    lid_angles.append(np.degrees(np.arctan2(up[0], -up[1])))
    lens = _part_vertices(camera, 1)
    lens_lengths.append(lens[:, 2].max() - _part_vertices(camera, 0)[:, 2].max())
    neck_ratios.append(bottle.mesh.vertices[:, 0].max())
  assert np.ptp(handle_reach) > 0.05 and np.ptp(lid_angles) > 20.0
  assert np.ptp(lens_lengths) > 0.05 and np.ptp(neck_ratios) > 0.01
  assert shapes.build_model(0, "train", 5, 0).name != shapes.build_model(0, "val", 5, 0).name


def test_rasteriser_matches_brute_force_and_culling():
  cam = raster.Camera(500.0, 500.0, 31.5, 23.5, 48, 64)
  rng = np.random.default_rng(0)
  tri = np.array([[[-0.03, -0.02, 0.5], [0.04, -0.01, 0.6], [0.0, 0.03, 0.55]]])
  vis = raster.rasterize(tri, cam, cull_backfaces=False)
  v, u = np.mgrid[0:48, 0:64]
  rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
  n = np.cross(tri[0, 1] - tri[0, 0], tri[0, 2] - tri[0, 0])
  z = (n @ tri[0, 0]) / (rays @ n)  # ray-plane intersection
  hit = rays * z[..., None]
  inside = np.ones((48, 64), bool)
  for k in range(3):  # same side of each edge as the opposite vertex, in 3D
    a, b, c = tri[0, k], tri[0, (k + 1) % 3], tri[0, (k + 2) % 3]
    inside &= np.cross(b - a, hit - a) @ n * (np.cross(b - a, c - a) @ n) >= 0
  covered = vis.face.reshape(48, 64) == 0
  assert inside.sum() > 100 and (covered == inside).mean() > 0.995
  np.testing.assert_allclose(vis.depth.reshape(48, 64)[covered], z[covered], atol=1e-12)
  # Closed, outward-wound models: back-face culling changes nothing, and silhouettes are hole-free.
  for c in range(6):
    m = shapes.build_model(1, "train", c, 0)
    rot = mesh_lib.rotation_x(rng.uniform(0, 6)) @ mesh_lib.rotation_y(rng.uniform(0, 6))
    tris = (0.2 * m.mesh.vertices @ rot.T + [0.0, 0.0, 0.5])[m.mesh.faces]
    full = raster.rasterize(tris, raster.CAMERA25, cull_backfaces=False)
    culled = raster.rasterize(tris, raster.CAMERA25)
    np.testing.assert_array_equal(full.depth, culled.depth)
    chunked = raster.rasterize(tris, raster.CAMERA25, chunk=997)  # many small batches
    np.testing.assert_array_equal(chunked.depth, culled.depth)
    sil = np.isfinite(culled.depth).reshape(480, 640).astype(np.uint8)
    contours, _ = cv2.findContours(sil, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = cv2.drawContours(np.zeros_like(sil), contours, -1, 1, -1)
    assert sil.sum() > 1000 and (filled - sil).sum() == 0  # no holes inside the silhouette


def _fake_frame(mug_pixels, handle_pixels, valid_pixels):
  """A frame with one mug: mug_pixels visible, the first handle_pixels on the handle."""
  model = shapes.build_model(0, "train", 5, 0)
  mask = np.full((480, 640), 255, np.uint8)
  part = np.full((480, 640), -1, np.int8)
  depth = np.zeros((480, 640), np.uint16)
  flat = np.arange(mug_pixels)
  mask.reshape(-1)[flat] = 1
  part.reshape(-1)[flat] = 0
  part.reshape(-1)[flat[:handle_pixels]] = shapes.MUG_HANDLE_PART
  depth.reshape(-1)[flat[:valid_pixels]] = 700
  inst = render.Instance(1, model, 0.15, np.eye(3), np.array([0, 0, 0.7]), None)
  return render.Frame(None, depth, mask, None, part, [inst])


def test_label_filter_and_handle_visibility():
  assert labels.annotate(_fake_frame(1000, 0, labels.MIN_PIXELS - 1)).instance_ids == []
  ann = labels.annotate(_fake_frame(1000, 29, labels.MIN_PIXELS))
  assert ann.instance_ids == [1] and ann.handle_visibility == [0]  # 29 < 3 % of 1000
  assert labels.annotate(_fake_frame(1000, 30, 1000)).handle_visibility == [1]
  assert labels.annotate(_fake_frame(200, 15, 200)).handle_visibility == [0]  # < 16 pixels
  assert labels.annotate(_fake_frame(200, 16, 200)).handle_visibility == [1]


def test_depth_noise_keeps_the_scene_and_adds_holes():
  clean = scene.sample_frame(SEED, "train", 1, MODELS)
  noisy = scene.sample_frame(SEED, "train", 1, MODELS, depth_noise=True)
  np.testing.assert_array_equal(clean.rgb, noisy.rgb)
  np.testing.assert_array_equal(clean.mask, noisy.mask)
  both = (clean.depth > 0) & (noisy.depth > 0)
  diff = np.abs(clean.depth[both].astype(np.int32) - noisy.depth[both])
  assert 0.3 < np.mean(diff) < 10.0  # millimetres
  assert np.count_nonzero(noisy.depth == 0) > np.count_nonzero(clean.depth == 0) + 500


def test_bad_arguments_raise():
  with pytest.raises(ValueError, match="split"):
    scene.sample_frame(0, "test", 0, 2)
  with pytest.raises(ValueError, match="num_train"):
    dataset.generate("/nonexistent", -1, 0)
  with pytest.raises(ValueError, match="triangles"):
    raster.rasterize(np.zeros((4, 3)), raster.CAMERA25)


# ---- The hard split (--difficulty hard) ----

SMALL = raster.Camera(500.0, 500.0, 99.5, 99.5, 200, 200)
QUIET = hard_lib.HARD._replace(  # one cause at a time: everything else off
  edge_hole_prob=0.0,
  dark_hole_prob=0.0,
  glossy_hole_prob=0.0,
  speckle_prob=0.0,
  blobs_per_image=0.0,
  grazing_cos=0.0,
)


def _corrupt(depth, params, rgb=None, glossy=None, seed=0):
  rgb = np.full(depth.shape + (3,), 200, np.uint8) if rgb is None else rgb
  glossy = np.zeros(depth.shape, bool) if glossy is None else glossy
  return hard_lib.corrupt_depth(depth, rgb, glossy, np.random.default_rng(seed), params, SMALL)


@pytest.mark.parametrize("z", [0.5, 1.0, 2.5])
def test_hard_depth_noise_grows_with_depth_squared(z):
  params = QUIET._replace(speckle_prob=0.01)
  out = _corrupt(np.full((200, 200), z), params)
  valid = out.depth > 0
  n = valid.size
  # Isolated dropout: a binomial fraction (4 sigma); noise: sample std vs sigma(z) (n = 40k,
  # so the std of the estimate is ~0.4 %).
  assert abs(1 - valid.mean() - 0.01) < 4 * np.sqrt(0.01 * 0.99 / n)
  err = out.depth[valid] - z
  want = 0.001 + 0.002 * z**2
  np.testing.assert_allclose(err.std(), want, rtol=0.02)
  assert abs(err.mean()) < 4 * want / np.sqrt(valid.sum())


def test_hard_depth_holes_at_edges_dark_and_glossy_pixels():
  depth = np.full((200, 200), 1.0)
  depth[:, 100:] = 0.7  # a 30 cm step between columns 99 and 100
  params = QUIET._replace(edge_hole_prob=0.7)
  out = _corrupt(depth, params)
  band = np.zeros(200, bool)
  band[99 - params.edge_band : 100 + params.edge_band + 1] = True  # both sides of the jump
  np.testing.assert_array_equal(hard_lib.depth_edges(depth, params)[1:-1], np.tile(band, (198, 1)))
  lost = out.depth == 0
  assert abs(lost[:, band].mean() - 0.7) < 4 * np.sqrt(0.21 / lost[:, band].size)
  assert not lost[:, ~band].any()

  flat = np.full((200, 200), 0.8)
  rgb = np.full((200, 200, 3), 200, np.uint8)
  rgb[:100] = 20  # dark top half
  glossy = np.zeros((200, 200), bool)
  glossy[:, :50] = True
  out = _corrupt(flat, QUIET._replace(dark_hole_prob=0.5, glossy_hole_prob=0.6), rgb, glossy)
  lost = out.depth == 0
  for region, p in ((lost[100:, 50:], 0.0), (lost[:100, 50:], 0.5), (lost[100:, :50], 0.6)):
    assert abs(region.mean() - p) < 4 * np.sqrt(p * (1 - p) / region.size) + 1e-12, p
  both = lost[:100, :50].mean()  # independent causes: 1 - 0.5 * 0.4
  assert abs(both - 0.8) < 4 * np.sqrt(0.16 / 5000)
  # Invalid stays invalid, and nothing turns negative.
  flat[:10] = 0
  out = _corrupt(flat, hard_lib.HARD)
  assert (out.depth[:10] == 0).all() and (out.depth >= 0).all()


def test_hard_depth_grazing_holes_follow_the_surface_angle():
  """A plane n . p = c with n 75 degrees from the optical axis: |cos(n, ray)| is analytic."""
  theta = np.deg2rad(75.0)
  n = np.array([np.sin(theta), 0.0, np.cos(theta)])
  v, u = np.mgrid[0:200, 0:200]
  rays = np.stack([(u - SMALL.cx) / SMALL.fx, (v - SMALL.cy) / SMALL.fy, np.ones((200, 200))], -1)
  depth = 0.5 / (rays @ n)  # z of the ray's hit: z (n . ray) = c
  cos = np.abs(rays @ n) / np.linalg.norm(rays, axis=-1)
  assert cos.min() < 0.2 and cos.max() > 0.3  # the threshold 0.25 crosses the image
  holes = _corrupt(depth, QUIET._replace(grazing_cos=0.25)).holes["grazing"]
  inner = (slice(4, -4), slice(4, -4))  # the stencil's reach from the border
  assert (holes[inner] == (cos[inner] < 0.25)).mean() > 0.99


def _disc(shape, centre, radius):
  v, u = np.indices(shape)
  return np.hypot(v - centre[0], u - centre[1]) <= radius


@pytest.mark.parametrize("mode", ["erode", "dilate", "bleed"])
@pytest.mark.parametrize("iou", [0.6, 0.75, 0.9])
def test_hard_mask_corruption_hits_the_requested_iou(mode, iou):
  gt = _disc((120, 160), (60, 60), 25)
  neighbour = _disc((120, 160), (60, 115), 31) & ~gt  # touches the disc on its right
  out = hard_lib.corrupt_mask(gt, neighbour, mode, iou, bleed_radius=60.0)
  measured = (out & gt).sum() / (out | gt).sum()
  assert abs(measured - iou) <= 1.0 / gt.sum()
  if mode == "erode":
    assert (out <= gt).all() and not (gt & ~out)[60, 55:66].any()  # the centre survives
  else:
    assert (out >= gt).all()
    added = out & ~gt
    if mode == "bleed":  # the neighbour has enough pixels: all of them come from it
      assert (added <= neighbour).all()
      small = _disc((120, 160), (60, 89), 5) & ~gt  # too few: the rest from the background
      out = hard_lib.corrupt_mask(gt, small, mode, iou, bleed_radius=60.0)
      assert (out >= small).all() and abs((out & gt).sum() / out.sum() - iou) <= 1.0 / gt.sum()
    else:
      assert (added & ~neighbour).sum() > 0.3 * added.sum()  # grows on every side
  with pytest.raises(ValueError, match="mode"):
    hard_lib.corrupt_mask(gt, neighbour, "shift", iou)


def test_hard_split_keeps_the_standard_scene_apart_from_its_occluders():
  """Occluders draw from their own RNG stream: without them the frame is the standard one."""
  none = hard_lib.HARD._replace(occluders=(0, 0))
  for index in range(2):
    standard = scene.sample_frame(SEED, "val", index, 2)
    bare = scene.sample_frame(SEED, "val", index, 2, hard=none)
    for a, b in zip(standard[:5], bare[:5]):
      np.testing.assert_array_equal(a, b)


def test_hard_split_occludes_more():
  visible = {"standard": 0, "hard": 0}
  lost_a_tenth = 0
  for index in range(6):
    frames = {d: dataset.render_image(SEED, "val", index, 2, difficulty=d) for d in visible}
    if frames["hard"][2] != frames["standard"][2]:
      continue  # re-drawn: another scene
    for inst_id in frames["standard"][1].instance_ids:
      pixels = {d: int((f[0].mask == inst_id).sum()) for d, f in frames.items()}
      for d in visible:
        visible[d] += pixels[d]
      assert pixels["hard"] <= pixels["standard"]  # occluders only ever hide
      lost_a_tenth += pixels["hard"] < 0.9 * pixels["standard"]
  assert visible["hard"] < 0.99 * visible["standard"] and lost_a_tenth >= 1, visible


@pytest.fixture(scope="module")
def hard_root(tmp_path_factory):
  out = str(tmp_path_factory.mktemp("synthetic_hard") / "hard")
  argv = ["--out", out, "--train", "0", "--test", "3", "--seed", str(SEED), "--workers", "1"]
  synthetic_cli.main(argv + ["--train-models", "1", "--val-models", "2", "--difficulty", "hard"])
  return out


def test_hard_split_files_keep_exact_gt_and_imperfect_detections(hard_root):
  with open(os.path.join(hard_root, "synthetic_info.json")) as f:
    info = json.load(f)
  assert info["difficulty"] == "hard" and info["hard"]["mask_iou"] == [0.6, 0.9]
  lo, hi = hard_lib.HARD.mask_iou
  ious = []
  for index in range(3):
    frame, annotation, _ = dataset.render_image(SEED, "val", index, 2, difficulty="hard")
    prefix = os.path.join(hard_root, "camera", writer.image_key("val", index))
    _, depth, mask, coord, label = _read(prefix)
    # GT exact: the label, the instance mask and the NOCS map are the clean frame's.
    np.testing.assert_array_equal(mask[..., 2], frame.mask)
    np.testing.assert_array_equal(coord, writer.encode_coord(frame.nocs, frame.mask != 255))
    want = writer.label_dict(annotation)
    assert label["instance_ids"] == want["instance_ids"] and label["class_ids"] == want["class_ids"]
    for key in ("bboxes", "rotations", "translations", "scales", "sizes"):
      np.testing.assert_array_equal(label[key], want[key])
    # The depth is the sensor's: holes, and noise where both have depth.
    holes = (frame.depth > 0) & (depth == 0)
    assert holes.mean() > 0.01
    both = (frame.depth > 0) & (depth > 0)
    assert np.abs(depth[both].astype(np.int32) - frame.depth[both]).mean() > 0.5  # mm
    name = f"results_val_{writer.image_key('val', index)[4:].replace('/', '_')}.pkl"
    with open(os.path.join(hard_root, "segmentation_results", "CAMERA25", name), "rb") as f:
      res = pickle.load(f)
    np.testing.assert_array_equal(res["gt_class_ids"], label["class_ids"])
    np.testing.assert_array_equal(res["gt_bboxes"], label["bboxes"])
    for k, inst_id in enumerate(label["instance_ids"]):
      gt, pred = mask[..., 2] == inst_id, res["pred_masks"][..., k]
      iou = (gt & pred).sum() / (gt | pred).sum()
      assert lo - 1.0 / gt.sum() <= iou <= hi + 1.0 / gt.sum()
      ious.append(iou)
      rows, cols = np.nonzero(pred)
      box = [rows.min(), cols.min(), rows.max() + 1, cols.max() + 1]
      np.testing.assert_array_equal(res["pred_bboxes"][k], box)
  assert len(ious) >= 3 and np.ptp(ious) > 0.02  # drawn per detection, not one fixed amount


def test_hard_difficulty_arguments_are_checked():
  with pytest.raises(ValueError, match="difficulty"):
    dataset.generate("/nonexistent", 1, 1, difficulty="harder")
  with pytest.raises(ValueError, match="depth_noise"):
    dataset.generate("/nonexistent", 1, 1, depth_noise=True, difficulty="hard")
