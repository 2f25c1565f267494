"""Tests of sphere_jax/predict/inputs.py and masks.py: every input form parses to the right
arrays (hand-made files in tmp_path), and every bad input raises naming the file or flag."""

import os
import pickle

import cv2
import numpy as np
import pytest

from sphere_jax.config import NOCS_CATEGORIES
from sphere_jax.predict import inputs, masks

H, W = 6, 8


def _png(path, array) -> str:
  os.makedirs(os.path.dirname(path), exist_ok=True)
  assert cv2.imwrite(str(path), array)
  return str(path)


def _text(path, text) -> str:
  with open(path, "w") as f:
    f.write(text)
  return str(path)


# --- intrinsics -------------------------------------------------------------------------------


def test_intrinsics_dataset_names_are_the_nocs_cameras():
  np.testing.assert_array_equal(
    inputs.Intrinsics("camera").for_image("x.png"), [577.5, 577.5, 319.5, 239.5]
  )
  np.testing.assert_allclose(
    inputs.Intrinsics("real").for_image("x.png"), [591.0125, 590.16775, 322.525, 244.11084]
  )


@pytest.mark.parametrize("spec", ["500,501,320.5,240", "500 501 320.5 240", " 5e2, 501,320.5,240 "])
def test_intrinsics_four_numbers(spec):
  np.testing.assert_array_equal(inputs.Intrinsics(spec).for_image("x"), [500, 501, 320.5, 240])


def test_intrinsics_files_3x3_and_four_numbers(tmp_path):
  matrix = _text(tmp_path / "k.txt", "500 0 320.5\n0 501 240\n0 0 1\n")
  np.testing.assert_array_equal(inputs.Intrinsics(matrix).for_image("x"), [500, 501, 320.5, 240])
  four = _text(tmp_path / "k4.txt", "500, 501, 320.5, 240\n")
  np.testing.assert_array_equal(inputs.Intrinsics(four).for_image("x"), [500, 501, 320.5, 240])


def test_intrinsics_housecat6d_reads_each_scene_file(tmp_path):
  for scene, fx in (("scene01", 900.0), ("scene02", 910.0)):
    os.makedirs(tmp_path / scene / "rgb")
    _text(tmp_path / scene / "intrinsics.txt", f"{fx} 0 548\n0 {fx + 1} 426\n0 0 1\n")
  k = inputs.Intrinsics("housecat6d")
  np.testing.assert_array_equal(
    k.for_image(str(tmp_path / "scene02" / "rgb" / "000003.png")), [910, 911, 548, 426]
  )
  np.testing.assert_array_equal(
    k.for_image(str(tmp_path / "scene01" / "rgb" / "000000.png")), [900, 901, 548, 426]
  )
  os.makedirs(tmp_path / "scene03" / "rgb")
  with pytest.raises(FileNotFoundError, match=r"scene03/intrinsics.txt"):
    k.for_image(str(tmp_path / "scene03" / "rgb" / "000000.png"))


def test_bad_intrinsics_are_named(tmp_path):
  with pytest.raises(ValueError, match=r"--intrinsics 'kinect' is neither a file"):
    inputs.Intrinsics("kinect")
  with pytest.raises(ValueError, match=r"--intrinsics '1,2,3' is neither"):
    inputs.Intrinsics("1,2,3")
  with pytest.raises(ValueError, match="fx, fy > 0"):
    inputs.Intrinsics("0,500,320,240")
  transposed = _text(tmp_path / "t.txt", "500 0 0\n0 501 0\n320.5 240 1\n")
  with pytest.raises(ValueError, match=r"t.txt is not \[\[fx, 0, cx\].*transposed"):
    inputs.Intrinsics(transposed)
  words = _text(tmp_path / "w.txt", "fx=500 fy=500\n")
  with pytest.raises(ValueError, match=r"w.txt holds text that is not numbers"):
    inputs.Intrinsics(words)
  six = _text(tmp_path / "six.txt", "1 2 3 4 5 6")
  with pytest.raises(ValueError, match=r"six.txt holds 6 numbers"):
    inputs.Intrinsics(six)


# --- classes ----------------------------------------------------------------------------------


def test_classes_by_name_or_one_based_id():
  np.testing.assert_array_equal(inputs.parse_classes("bottle,Mug, 4", NOCS_CATEGORIES), [0, 5, 3])
  assert inputs.parse_classes(None, NOCS_CATEGORIES) is None
  with pytest.raises(ValueError, match=r"unknown class 'cup'.*bottle, bowl, camera"):
    inputs.parse_classes("mug,cup", NOCS_CATEGORIES)
  with pytest.raises(ValueError, match=r"id 0 is outside 1..6 \(ids are 1-based"):
    inputs.parse_classes("0", NOCS_CATEGORIES)
  with pytest.raises(ValueError, match=r"id 7 is outside 1..6"):
    inputs.parse_classes("7", NOCS_CATEGORIES)


# --- depth ------------------------------------------------------------------------------------


def test_depth_png_units_and_invalid_pixels(tmp_path):
  raw = np.array([[0, 1, 1000, 65535]], np.uint16)
  path = _png(tmp_path / "d.png", raw)
  got = inputs.load_depth(path, 0.001)
  assert got.dtype == np.float32
  # Bit-identical to the dataset readers' millimetres / 1000.0 in float32.
  np.testing.assert_array_equal(got, raw.astype(np.float32) / 1000.0)
  np.testing.assert_allclose(inputs.load_depth(path, 0.0001), [[0, 1e-4, 0.1, 6.5535]], rtol=1e-6)


def test_depth_nocs_encoded_png_and_npy(tmp_path):
  mm = np.array([[500, 32001, 1234]], np.int32)
  bgr = np.zeros((1, 3, 3), np.uint8)
  bgr[..., 1], bgr[..., 2] = mm // 256, mm % 256  # depth = G * 256 + R (OpenCV channels 1, 2)
  got = inputs.load_depth(_png(tmp_path / "enc.png", bgr), 0.001)
  np.testing.assert_allclose(got, [[0.5, 0.0, 1.234]], rtol=1e-6)  # 32001 marks background
  npy = tmp_path / "d.npy"
  np.save(npy, np.array([[0.5, np.nan, -1.0, np.inf]], np.float32))
  np.testing.assert_array_equal(inputs.load_depth(str(npy), 1.0), [[0.5, 0, 0, 0]])


def test_bad_depth_files_are_named(tmp_path):
  gray8 = _png(tmp_path / "gray8.png", np.zeros((2, 2), np.uint8))
  with pytest.raises(ValueError, match=r"--depth .*gray8.png: dtype uint8"):
    inputs.load_depth(gray8, 0.001)
  broken = _text(tmp_path / "broken.png", "not a png")
  with pytest.raises(ValueError, match=r"--depth .*broken.png: cannot read it"):
    inputs.load_depth(broken, 0.001)
  objects = tmp_path / "obj.npy"
  np.save(objects, np.array([{"a": 1}], object), allow_pickle=True)
  with pytest.raises(ValueError, match=r"--depth .*obj.npy: cannot read it as a NumPy array"):
    inputs.load_depth(str(objects), 1.0)
  with pytest.raises(ValueError, match="--depth_scale must be a positive"):
    inputs.load_depth(gray8, 0.0)


# --- image pairing ----------------------------------------------------------------------------


def _nocs_image(folder, stem, ids=None, meta="1 1 02876657 m0\n"):
  """A NOCS-layout image: colour, uint16 depth, id mask and meta in one folder."""
  _png(folder / f"{stem}_color.png", np.zeros((H, W, 3), np.uint8))
  _png(folder / f"{stem}_depth.png", np.full((H, W), 800, np.uint16))
  if ids is None:
    ids = np.full((H, W), 255, np.uint8)
    ids[1:4, 2:5] = 1
  _png(folder / f"{stem}_mask.png", ids)
  if meta is not None:
    _text(folder / f"{stem}_meta.txt", meta)


def test_nocs_folder_pairs_by_stem_and_finds_meta(tmp_path):
  folder = tmp_path / "val"
  for stem in ("0001", "0000"):
    _nocs_image(folder, stem)
  _png(folder / "0000_coord.png", np.zeros((H, W, 3), np.uint8))  # NOCS maps are not images
  files = inputs.list_images(str(folder), str(folder), str(folder))
  assert [f.stem for f in files] == ["0000", "0001"]
  f = files[0]
  assert (f.rgb, f.depth, f.masks, f.meta) == tuple(
    str(folder / f"0000_{r}") for r in ("color.png", "depth.png", "mask.png", "meta.txt")
  )


def _housecat6d_label(path, instance_ids, class_ids) -> str:
  n = len(instance_ids)
  label = {
    "instance_ids": np.array(instance_ids),
    "class_ids": np.array(class_ids),
    "bboxes": np.tile([0, 0, 2, 2], (n, 1)),
    "rotations": np.tile(np.eye(3), (n, 1, 1)),
    "translations": np.tile([0.0, 0.0, 1.0], (n, 1)),
    "gt_scales": np.tile([0.1, 0.1, 0.1], (n, 1)),
  }
  os.makedirs(os.path.dirname(path), exist_ok=True)
  return _pickle(path, label)


def test_housecat6d_folders_pair_by_stem_with_their_labels(tmp_path):
  scene = tmp_path / "scene01"
  for stem in ("000000", "000001"):
    _png(scene / "rgb" / f"{stem}.png", np.zeros((H, W, 3), np.uint8))
    _png(scene / "depth" / f"{stem}.png", np.zeros((H, W), np.uint16))
    _png(scene / "instance" / f"{stem}.png", _ids())
  label = _housecat6d_label(scene / "labels" / "000001_label.pkl", [1, 3], [4, 8])
  _png(scene / "rgb" / "000000_overlay.png", np.zeros((H, W, 3), np.uint8))  # an earlier --out
  files = inputs.list_images(*(str(scene / d) for d in ("rgb", "depth", "instance")))
  assert [(f.stem, os.path.relpath(f.masks, scene), f.meta) for f in files] == [
    ("000000", "instance/000000.png", None),
    ("000001", "instance/000001.png", label),
  ]
  got = masks.read_instances(files[1].masks, (H, W), 10, meta=files[1].meta)
  np.testing.assert_array_equal(got.class_ids, [3, 7])  # cup, glass: 1-based in the file
  np.testing.assert_array_equal(got.masks, [_ids() == 1, _ids() == 3])


def test_results_pickles_pair_by_scene_and_stem(tmp_path):
  scene = tmp_path / "scene_2"
  _png(scene / "0003_color.png", np.zeros((H, W, 3), np.uint8))
  _png(scene / "0003_depth.png", np.zeros((H, W), np.uint16))
  seg = tmp_path / "seg"
  os.makedirs(seg)
  for name in ("results_test_scene_1_0003.pkl", "results_test_scene_2_0003.pkl"):
    _text(seg / name, "")
  (f,) = inputs.list_images(str(scene), str(scene), str(seg))
  assert f.masks == str(seg / "results_test_scene_2_0003.pkl") and f.meta is None


def test_bad_image_sets_name_the_flag(tmp_path):
  folder = tmp_path / "val"
  _nocs_image(folder, "0000")
  rgb = str(folder / "0000_color.png")
  with pytest.raises(FileNotFoundError, match=r"--depth .*nope.png: no such file"):
    inputs.list_images(rgb, str(folder / "nope.png"), rgb)
  with pytest.raises(ValueError, match=r"--rgb .* is a file but --depth .* is not"):
    inputs.list_images(rgb, str(folder), rgb)
  with pytest.raises(ValueError, match=r"--rgb .* is a folder but --masks .* is not"):
    inputs.list_images(str(folder), str(folder), rgb)
  other = tmp_path / "other"
  os.makedirs(other)
  with pytest.raises(FileNotFoundError, match=r"--depth .*other: no file for image '0000'"):
    inputs.list_images(str(folder), str(other), str(folder))
  with pytest.raises(FileNotFoundError, match=r"--masks .*other: no masks for image .*0000_color"):
    inputs.list_images(str(folder), str(folder), str(other))
  os.makedirs(folder / "0000")  # a binary-mask folder beside the id PNG: which one?
  with pytest.raises(ValueError, match=r"several masks match image '0000'"):
    inputs.list_images(str(folder), str(folder), str(folder))


# --- masks ------------------------------------------------------------------------------------


def _ids():
  ids = np.full((H, W), 255, np.uint8)
  ids[0:2, 0:3] = 3
  ids[3:5, 4:8] = 1
  ids[5, 0] = 7  # in the PNG, not in the meta: a distractor without a class
  return ids


def test_id_png_with_meta_gives_meta_order_and_classes(tmp_path):
  path = _png(tmp_path / "0000_mask.png", _ids())
  # CAMERA meta lines: inst class synset model; class 0 is a distractor, instance 9 is absent.
  meta = _text(tmp_path / "0000_meta.txt", "3 6 03797390 a\n9 2 x b\n1 1 02876657 c\n7 0 0 d\n")
  got = masks.read_instances(path, (H, W), 6, meta=meta)
  np.testing.assert_array_equal(got.class_ids, [5, 0])
  np.testing.assert_array_equal(got.masks, [_ids() == 3, _ids() == 1])
  np.testing.assert_array_equal(got.bboxes, [[0, 0, 2, 3], [3, 4, 5, 8]])
  np.testing.assert_array_equal(got.scores, [1, 1])
  assert got.sources == ("instance 3", "instance 1") and got.ground_truth is None


def test_id_png_with_classes_takes_ids_in_order_and_wins_over_meta(tmp_path):
  path = _png(tmp_path / "0000_mask.png", _ids())
  meta = _text(tmp_path / "0000_meta.txt", "3 6 x a\n")
  got = masks.read_instances(path, (H, W), 6, classes=np.array([1, 2, 3]), meta=meta)
  np.testing.assert_array_equal(got.class_ids, [1, 2, 3])
  np.testing.assert_array_equal(got.masks, [_ids() == 1, _ids() == 3, _ids() == 7])
  one = masks.read_instances(path, (H, W), 6, classes=np.array([4]))
  np.testing.assert_array_equal(one.class_ids, [4, 4, 4])


def test_id_png_errors_name_the_file(tmp_path):
  path = _png(tmp_path / "0000_mask.png", _ids())
  with pytest.raises(ValueError, match=r"0000_mask.png holds instance ids \[1, 3, 7\] but no"):
    masks.read_instances(path, (H, W), 6)
  with pytest.raises(ValueError, match=r"--classes gives 2 classes but the mask .*\[1, 3, 7\]"):
    masks.read_instances(path, (H, W), 6, classes=np.array([0, 1]))
  with pytest.raises(ValueError, match=r"0000_mask.png is 8x6 \(WxH\) but the colour image is"):
    masks.read_instances(path, (H + 1, W), 6, classes=np.array([0]), rgb_path="the colour image")
  meta = _text(tmp_path / "bad_meta.txt", "1 9 x a\n")
  with pytest.raises(ValueError, match=r"bad_meta.txt: class id of instance 0 is 9"):
    masks.read_instances(path, (H, W), 6, meta=meta)
  other = _text(tmp_path / "other_meta.txt", "2 1 x a\n4 2 x b\n")
  with pytest.raises(
    ValueError,
    match=r"other_meta.txt names instance ids \[2, 4\] but mask .*"
    r"0000_mask.png holds \[1, 3, 7\]: none is found",
  ):
    masks.read_instances(path, (H, W), 6, meta=other)
  broken = _text(tmp_path / "broken_meta.txt", "1 one x a\n")
  with pytest.raises(ValueError, match=r"malformed line 1 of .*broken_meta.txt"):
    masks.read_instances(path, (H, W), 6, meta=broken)


def test_binary_mask_folder_one_instance_per_file(tmp_path):
  a = np.zeros((H, W), np.uint8)
  a[1, 1:3] = 255
  b = np.zeros((H, W, 3), np.uint8)
  b[4, 5] = (0, 0, 1)  # any non-zero channel is object
  _png(tmp_path / "m" / "b.png", b)
  _png(tmp_path / "m" / "a.png", a)
  _text(tmp_path / "m" / "notes.txt", "ignored")
  got = masks.read_instances(str(tmp_path / "m"), (H, W), 6, classes=np.array([5, 0]))
  np.testing.assert_array_equal(got.masks, [a > 0, b.any(-1)])
  np.testing.assert_array_equal(got.class_ids, [5, 0])
  assert got.sources == ("a.png", "b.png")
  with pytest.raises(ValueError, match=r"folder of binary masks: pass --classes .*a.png, b.png"):
    masks.read_instances(str(tmp_path / "m"), (H, W), 6)
  os.makedirs(tmp_path / "empty")
  with pytest.raises(FileNotFoundError, match=r"--masks .*empty: no mask images"):
    masks.read_instances(str(tmp_path / "empty"), (H, W), 6, classes=np.array([0]))


@pytest.mark.parametrize("on", [1, 255])
def test_a_single_binary_mask_png_is_one_object_never_the_background(tmp_path, on):
  """A 0/255 (or 0/1) mask PNG used to be read as an id mask: its object became the background
  (a box of the whole image). It is one object, the non-zero pixels; --classes names it."""
  binary = np.zeros((H, W), np.uint8)
  binary[2:4, 3:6] = on
  path = _png(tmp_path / "cup.png", binary)
  got = masks.read_instances(path, (H, W), 6, classes=np.array([5]))
  np.testing.assert_array_equal(got.masks, [binary > 0])
  np.testing.assert_array_equal(got.bboxes, [[2, 3, 4, 6]])
  np.testing.assert_array_equal(got.class_ids, [5])
  with pytest.raises(ValueError, match=rf"--masks .*cup\.png is a single binary mask \(values "
                     rf"\[0, {on}\]\): pass --classes NAME"):  # fmt: skip
    masks.read_instances(path, (H, W), 6)


def test_an_image_that_is_not_a_mask_is_refused(tmp_path):
  depth = (np.arange(H * W).reshape(H, W) * 37 + 500).astype(np.uint16)  # a depth PNG
  with pytest.raises(ValueError, match=r"--masks .*d\.png is not an instance mask: 48 distinct "
                     r"values up to 2239 \(a depth or colour image\?\)"):  # fmt: skip
    masks.read_instances(_png(tmp_path / "d.png", depth), (H, W), 6, classes=np.array([0]))
  photo = np.random.default_rng(0).integers(0, 256, (H, W, 3), np.uint8)
  _png(tmp_path / "m" / "photo.png", photo)
  with pytest.raises(ValueError, match=r"photo\.png is not a binary mask: 48 distinct values"):
    masks.read_instances(str(tmp_path / "m"), (H, W), 6, classes=np.array([0]))


def _results(**overrides):
  m = np.zeros((H, W, 2), bool)
  m[0, 0:2, 0] = True
  m[2:4, 3, 1] = True
  rt = np.eye(4)
  rt[:3, :3] *= 0.2
  rt[:3, 3] = (0, 0, 1)
  data = {
    "image_path": "data/real/test/scene_1/0000",
    "pred_class_ids": np.array([2, 6]),
    "pred_masks": m,
    "pred_scores": np.array([0.9, 0.4], np.float32),
    "pred_bboxes": np.array([[0, 0, 1, 2], [2, 3, 4, 4]], np.int32),
    "gt_class_ids": np.array([6]),
    "gt_bboxes": np.array([[2, 3, 4, 4]]),
    "gt_RTs": rt[None],
    "gt_scales": np.array([[0.5, 0.5, 0.7]]),
  }
  data.update(overrides)
  return data


def _pickle(path, data) -> str:
  with open(path, "wb") as f:
    pickle.dump(data, f)
  return str(path)


def test_results_pickle_detections_and_ground_truth(tmp_path):
  data = _results()
  got = masks.read_instances(_pickle(tmp_path / "results_0000.pkl", data), (H, W), 6)
  np.testing.assert_array_equal(got.masks, np.moveaxis(data["pred_masks"], -1, 0))
  np.testing.assert_array_equal(got.class_ids, [1, 5])  # 1-based in the file
  np.testing.assert_array_equal(got.scores, data["pred_scores"])
  np.testing.assert_array_equal(got.bboxes, data["pred_bboxes"])
  np.testing.assert_array_equal(got.ground_truth["gt_RTs"], data["gt_RTs"].astype(np.float32))
  np.testing.assert_array_equal(got.ground_truth["gt_handle_visibility"], [1])
  no_gt = {k: v for k, v in data.items() if not k.startswith("gt_")}
  got = masks.read_instances(_pickle(tmp_path / "results_0001.pkl", no_gt), (H, W), 6)
  assert got.ground_truth is None


def test_results_pickle_errors_name_the_file(tmp_path):
  def read(name, **overrides):
    return masks.read_instances(_pickle(tmp_path / name, _results(**overrides)), (H, W), 6)

  with pytest.raises(ValueError, match=r"results_a.pkl: pred_class_ids of instance 0 is 0"):
    read("results_a.pkl", pred_class_ids=np.array([0, 1]))
  with pytest.raises(ValueError, match=r"pred masks of .*results_b.pkl are \(6, 8, 1\)"):
    read("results_b.pkl", pred_masks=np.zeros((H, W, 1), bool))
  with pytest.raises(ValueError, match=r"results_c.pkl: gt_RTs of instance 0 has bottom row"):
    read("results_c.pkl", gt_RTs=np.eye(4)[None].transpose(0, 2, 1) + np.eye(4)[None, ::-1])
  with pytest.raises(ValueError, match=r"--classes: the results pickle .*results_d.pkl carries"):
    masks.read_instances(
      _pickle(tmp_path / "results_d.pkl", _results()), (H, W), 6, classes=np.array([0])
    )


def test_results_pickle_is_read_by_the_restricted_unpickler(tmp_path):
  class Evil:
    def __reduce__(self):
      return (os.system, ("touch " + str(tmp_path / "pwned"),))

  path = _pickle(tmp_path / "results_e.pkl", _results(pred_scores=Evil()))
  with pytest.raises(ValueError, match=r"results_e.pkl.*(posix|os)\.system"):
    masks.read_instances(path, (H, W), 6)
  assert not os.path.exists(tmp_path / "pwned")
