"""Tests for sphere_jax.eval.visualize: boxes land where an independent projection puts them."""

import cv2
import numpy as np

from sphere_jax.eval import visualize

K = (100.0, 100.0, 100.0, 100.0)  # fx, fy, cx, cy on a 200 x 200 image


def _rt(x):
  rt = np.eye(4)
  rt[:3, :3] *= 0.4  # 0.4 m cube from unit NOCS scales
  rt[:3, 3] = (x, 0.0, 1.5)
  return rt[None]


def _pixel(x, y, z):
  return round(100 * y / z + 100), round(100 * x / z + 100)  # (row, col)


def _has(image, rc, color, r=1):
  patch = image[rc[0] - r : rc[0] + r + 1, rc[1] - r : rc[1] + r + 1].reshape(-1, 3)
  return bool(np.any(np.all(patch == color, axis=1)))


def test_draw_poses_colours_where_boxes_project():
  black = np.zeros((200, 200, 3), np.uint8)
  out = visualize.draw_poses(
    black, K, _rt(0.3), np.ones((1, 3)), _rt(-0.3), np.ones((1, 3)), thickness=1
  )
  assert not black.any()  # the input is left alone
  # Midpoint of the top edge of each front face (z = 1.5 - 0.2), and of a vertical back edge.
  red_front = _pixel(0.3, -0.2, 1.3)
  green_front = _pixel(-0.3, -0.2, 1.3)
  green_back = _pixel(-0.5, 0.0, 1.7)
  red, green = (255, 0, 0), (0, 255, 0)
  assert _has(out, red_front, red) and not _has(out, red_front, green)
  assert _has(out, green_front, green) and not _has(out, green_front, red)
  assert _has(out, green_back, green)
  assert not out[_pixel(0.3, 0.0, 1.3)].any()  # face centres stay empty: outlines only
  assert not out[_pixel(-0.3, 0.0, 1.3)].any()
  assert set(map(tuple, out.reshape(-1, 3)[out.reshape(-1, 3).any(1)])) >= {red, green}


def test_axes_and_behind_camera():
  black = np.zeros((200, 200, 3), np.uint8)
  out = visualize.draw_poses(
    black,
    np.array([[100, 0, 100], [0, 100, 100], [0, 0, 1.0]]),
    _rt(0.0),
    np.ones((1, 3)),
    draw_axes=True,
    thickness=1,
  )
  # z axis from the centre (0, 0, 1.5) to (0, 0, 1.7) projects onto the principal point.
  assert _has(out, (100, 100), (0, 0, 255))
  assert _has(out, _pixel(0.1, 0.0, 1.5), (255, 0, 0))  # x axis, halfway
  behind = _rt(0.0)
  behind[0, 2, 3] = -2.0
  assert not visualize.draw_poses(black, K, behind, np.ones((1, 3))).any()
  unposed = np.eye(4)[None]
  unposed[0, 3, 3] = 0.0
  assert not visualize.draw_poses(black, K, unposed, np.ones((1, 3))).any()


def test_write_pose_images(tmp_path):
  result = {
    "pred_RTs": _rt(0.3),
    "pred_scales": np.ones((1, 3)),
    "gt_RTs": _rt(-0.3),
    "gt_scales": np.ones((1, 3)),
  }
  src = tmp_path / "in.png"
  cv2.imwrite(str(src), np.zeros((200, 200, 3), np.uint8))
  paths = visualize.write_pose_images(
    [result, result],
    [str(src), np.zeros((200, 200, 3), np.uint8)],
    K,
    str(tmp_path / "out"),
    max_images=2,
  )
  assert len(paths) == 2
  bgr = cv2.imread(paths[0])
  assert bgr is not None and (bgr[..., 2] == 255).any() and (bgr[..., 1] == 255).any()
