"""Tests of the hard split (sphere_jax.synthetic.hard, --difficulty hard).

Oracles: binomial / sample-std statistics of the depth corruption on hand-made depth maps,
analytic grazing angles of a tilted plane, mask IoUs measured against the GT masks on disk, and
the standard split's frames (occluders only ever hide).
"""

import json
import os
import pickle

import numpy as np
import pytest
from synthetic_files import SEED, read_image_files

from sphere_jax.cli import synthetic as synthetic_cli
from sphere_jax.synthetic import dataset, raster, scene, writer
from sphere_jax.synthetic import hard as hard_lib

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
  argv += ["--train_models", "1", "--val_models", "2", "--difficulty", "hard"]
  assert synthetic_cli.main(argv) == 0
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
    _, depth, mask, coord, label = read_image_files(prefix)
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
