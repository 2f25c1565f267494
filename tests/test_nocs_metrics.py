"""Tests for sphere_jax.eval.nocs_metrics: hand-computed cases per rule, and a loop oracle.

The oracle (`_oracle_*`) transcribes the reference NOCS / VI-Net evaluation one pair and one
prediction at a time in plain Python loops; the vectorised module must agree with it exactly.
"""

import math

import numpy as np
import pytest

from sphere_jax.eval import nocs_metrics as nm

pytestmark = pytest.mark.filterwarnings("ignore:classes .* have no GT instance")

NOCS = nm.PROTOCOLS["nocs"]
CLASSES = NOCS.class_names  # bottle bowl camera can laptop mug


def _rt(rotation=None, t=(0.0, 0.0, 1.0), scale=1.0):
  rt = np.eye(4)
  rt[:3, :3] = scale * (np.eye(3) if rotation is None else rotation)
  rt[:3, 3] = t
  return rt


def _rot(axis, degrees):
  c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
  if axis == "x":
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
  if axis == "y":
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _result(gt, pred, visibility=None):
  """gt: [(class_id, rt, scales)], pred: [(class_id, rt, scales, score)]."""
  return {
    "gt_class_ids": np.array([g[0] for g in gt], dtype=np.int32),
    "gt_RTs": np.array([g[1] for g in gt]).reshape(-1, 4, 4),
    "gt_scales": np.array([g[2] for g in gt], dtype=np.float64).reshape(-1, 3),
    "gt_handle_visibility": np.ones(len(gt)) if visibility is None else np.array(visibility),
    "gt_bboxes": np.zeros((len(gt), 4)),
    "pred_class_ids": np.array([p[0] for p in pred], dtype=np.int32),
    "pred_RTs": np.array([p[1] for p in pred]).reshape(-1, 4, 4),
    "pred_scales": np.array([p[2] for p in pred], dtype=np.float64).reshape(-1, 3),
    "pred_scores": np.array([p[3] for p in pred], dtype=np.float64),
    "pred_bboxes": np.ones((len(pred), 4)),
  }


SMALL = dict(
  iou_thresholds=(0.1, 0.25, 0.5, 0.75), degree_thresholds=(5, 10), shift_thresholds=(2, 5, 10)
)


# ---------------------------------------------------------------- rotation / translation errors


def test_rotation_error_symmetry_rules():
  gt = _rt(_rot("x", 20), t=(0.1, 0.0, 1.0), scale=0.3)
  about_y = _rt(_rot("x", 20) @ _rot("y", 30), t=(0.1, 0.0, 1.0), scale=0.7)  # same y axis
  tilted = _rt(_rot("x", 20) @ _rot("x", 10), t=(0.1, 0.03, 1.0), scale=0.3)
  err = nm.pairwise_pose_errors(np.stack([about_y, tilted]), gt[None], np.array([True]))
  np.testing.assert_allclose(err[:, 0, 0], [0.0, 10.0], atol=1e-6)  # bottle-like: y axis only
  np.testing.assert_allclose(err[:, 0, 1], [0.0, 3.0], atol=1e-9)  # cm
  err = nm.pairwise_pose_errors(np.stack([about_y, tilted]), gt[None], np.array([False]))
  np.testing.assert_allclose(err[:, 0, 0], [30.0, 10.0], atol=1e-6)  # full rotation, scale-free


def _single_pair_metrics(name, pred_rt, gt_rt, visibility=1, **kw):
  cid = CLASSES.index(name) + 1
  res = _result([(cid, gt_rt, (1, 1, 1))], [(cid, pred_rt, (1, 1, 1), 0.9)], [visibility])
  return nm.compute_metrics([res], CLASSES, NOCS.symmetric_names, **SMALL, **kw)


@pytest.mark.parametrize(
  "name, visibility, matched",
  [("bottle", 1, True), ("mug", 0, True), ("mug", 1, False), ("camera", 1, False)],
)
def test_y_rotated_prediction_pose_per_class(name, visibility, matched):
  # Rotated 30 degrees about its own y axis: 0 error for bottle and handle-less mug only.
  gt = _rt(t=(0.0, 0.0, 1.0), scale=0.2)
  pred = _rt(_rot("y", 30), t=(0.0, 0.0, 1.0), scale=0.2)
  m = _single_pair_metrics(name, pred, gt, visibility)
  c = CLASSES.index(name)
  assert m.num_pose_gt[c] == 1  # the pair is IoU-matched in every case
  assert m.pose_ap_at(5, 5)[c] == (1.0 if matched else 0.0)
  assert m.pose_ap_at(360, 5)[c] == 1.0  # translation alone always matches


# ------------------------------------------------------------------------------------ 3D IoU


def test_box_corners_layout():
  got = nm.box_corners(np.array([2.0, 4.0, 6.0]))
  assert got.shape == (3, 8)
  assert got[:, 0].tolist() == [1, 2, 3] and got[:, 3].tolist() == [-1, 2, -3]
  assert got[:, 5].tolist() == [1, -2, -3] and got[:, 7].tolist() == [-1, -2, -3]


def test_iou_quirk_hand_computed_axis_aligned_shift():
  # Unit cubes at z=2 and z=2.5, no rotation. Per corner k the quirk interval is
  # [min(x, y), z] (z dominates): GT widths {3,3,3,2, 2,2,2,1}, pred widths +0.5, GT inside.
  gt, pred = _rt(t=(0, 0, 2.0)), _rt(t=(0, 0, 2.5))
  quirk = nm.pairwise_iou(pred[None], np.ones((1, 3)), gt[None], np.ones((1, 3)), np.array([False]))
  fixed = nm.pairwise_iou(
    pred[None], np.ones((1, 3)), gt[None], np.ones((1, 3)), np.array([False]), corrected=True
  )
  expected = 432 / (3.5**3 * 2.5 * 2.5**3 * 1.5)  # = 0.17196...
  np.testing.assert_allclose(quirk[0, 0], expected, rtol=1e-6)
  np.testing.assert_allclose(fixed[0, 0], 1 / 3, rtol=1e-6)  # exact 3D IoU: 0.5 / 1.5
  assert quirk.dtype == np.float32


def test_iou_quirk_hand_computed_rotated_and_identical():
  # A unit cube rotated 90 degrees about z is the same box: corrected IoU 1. The quirk pairs
  # corner k with corner k, which moved: intersection widths {2,2,3,3,1,1,2,2} = 144,
  # both volumes 432, so 144 / (432 + 432 - 144) = 0.2.
  gt, pred = _rt(t=(0, 0, 2.0)), _rt(_rot("z", 90), t=(0, 0, 2.0))
  args = (np.ones((1, 3)), gt[None], np.ones((1, 3)), np.array([False]))
  np.testing.assert_allclose(nm.pairwise_iou(pred[None], *args)[0, 0], 0.2, rtol=1e-6)
  np.testing.assert_allclose(nm.pairwise_iou(pred[None], *args, corrected=True)[0, 0], 1.0, 1e-6)
  # Identical boxes: both are 1.
  np.testing.assert_allclose(nm.pairwise_iou(gt[None], *args)[0, 0], 1.0, rtol=1e-6)


def test_corrected_iou_is_enclosing_box_iou_when_rotated():
  # Box (a, b, c) rotated by phi about y: enclosing box a|cos|+c|sin| by b by a|sin|+c|cos|.
  a, b, c, phi = 0.3, 0.2, 0.1, math.radians(30)
  gt, pred = _rt(t=(0.05, 0, 1.0)), _rt(_rot("y", 30), t=(0.05, 0, 1.0))
  sx, sz = a * math.cos(phi) + c * math.sin(phi), a * math.sin(phi) + c * math.cos(phi)
  inter = min(a, sx) * b * min(c, sz)
  expected = inter / (a * b * c + sx * b * sz - inter)
  s = np.array([[a, b, c]])
  got = nm.pairwise_iou(pred[None], s, gt[None], s, np.array([False]), corrected=True)
  np.testing.assert_allclose(got[0, 0], expected, rtol=1e-6)


@pytest.mark.parametrize("corrected", [False, True])
def test_symmetry_sweep(corrected):
  # The sweep turns the prediction by multiples of 18 degrees: 54 + 306 = 360 restores it
  # exactly; 45 degrees cannot be undone (the nearest sweep angle leaves 9 degrees).
  s = np.array([[0.3, 0.5, 0.1]])
  gt = _rt(t=(0.02, 0.01, 0.8))
  p54, p45 = (_rt(_rot("y", d), t=(0.02, 0.01, 0.8)) for d in (54, 45))
  swept45 = [_rt(_rot("y", 45 + 18 * k), t=(0.02, 0.01, 0.8)) for k in range(20)]

  def iou(pred, sym):
    return nm.pairwise_iou(pred[None], s, gt[None], s, np.array([sym]), corrected=corrected)[0, 0]

  np.testing.assert_allclose(iou(p54, True), 1.0, rtol=1e-6)
  assert iou(p54, False) < 0.9
  assert iou(p45, False) < iou(p45, True) < 0.999
  np.testing.assert_allclose(iou(p45, True), max(iou(p, False) for p in swept45), rtol=1e-6)


def test_handle_visibility_controls_mug_sweep_end_to_end():
  gt = _rt(t=(0.02, 0.0, 0.8), scale=0.2)
  pred = _rt(_rot("y", 54), t=(0.02, 0.0, 0.8), scale=0.2)
  hidden = _single_pair_metrics("mug", pred, gt, visibility=0)
  shown = _single_pair_metrics("mug", pred, gt, visibility=1)
  k = CLASSES.index("mug")
  assert hidden.iou_ap_at(0.75)[k] == 1.0
  assert shown.iou_ap_at(0.75)[k] == 0.0
  # handle_mug=False (the HouseCat6D protocol) ignores the flag.
  assert _single_pair_metrics("mug", pred, gt, 0, handle_mug=False).iou_ap_at(0.75)[k] == 0.0


# ---------------------------------------------------------------------------------- matching


def test_greedy_iou_match_score_order_and_strict_threshold():
  # Rows in score order. A (first) takes GT0; B then finds GT0 taken and GT1 = 0.2 < 0.5: stops.
  iou = np.array([[0.8, 0.6], [0.7, 0.2]], dtype=np.float32)
  pred, gt = nm.greedy_iou_match(iou, [0.5])
  assert pred.tolist() == [[0, -1]] and gt.tolist() == [[0, -1]]
  # Scores swapped: B first takes GT0, A falls back to GT1 (0.6 > 0.5): both match.
  pred, _ = nm.greedy_iou_match(iou[::-1], [0.5])
  assert pred.tolist() == [[0, 1]]
  # Strict: exactly 0.5 does not match at 0.5, matches at 0.49; nothing below stops the walk.
  pred, _ = nm.greedy_iou_match(np.array([[0.5, 0.5]], np.float32), [0.5, 0.49])
  assert pred.tolist() == [[-1], [1]]


def test_score_order_changes_ap_end_to_end():
  # Two cans; predictions are copies of the GT boxes with controlled overlaps via sizes.
  cid = CLASSES.index("can") + 1
  g0, g1 = _rt(t=(0, 0, 1.0), scale=0.1), _rt(t=(0.5, 0, 1.0), scale=0.1)
  gts = [(cid, g0, (1, 1, 1)), (cid, g1, (1, 1, 1))]
  exact, fp = (cid, g0, (1, 1, 1)), (cid, _rt(t=(3, 3, 3), scale=0.1), (1, 1, 1))
  good_first = nm.compute_metrics([_result(gts, [exact + (0.9,), fp + (0.1,)])], CLASSES, **SMALL)
  fp_first = nm.compute_metrics([_result(gts, [exact + (0.1,), fp + (0.9,)])], CLASSES, **SMALL)
  k = CLASSES.index("can")
  assert good_first.iou_ap_at(0.5)[k] == 0.5  # TP at rank 1: recall 0.5 at precision 1
  assert fp_first.iou_ap_at(0.5)[k] == 0.25  # TP at rank 2: recall 0.5 at precision 0.5


def test_greedy_pose_match_inclusive_thresholds_and_order():
  # Exactly 5 degrees / 5 cm count at (5, 5); GTs visited by ascending deg + cm.
  errors = np.array([[[5.0, 5.0], [1.0, 1.0]], [[5.0, 4.0], [9.0, 9.0]]])
  pred, gt = nm.greedy_pose_match(errors, [5.0, 4.99], [5.0])
  assert pred[0, 0].tolist() == [1, 0]  # pred 0 takes its closest GT 1, pred 1 takes GT 0
  assert pred[1, 0].tolist() == [1, -1]  # 4.99 degrees: 5.0 no longer counts
  assert gt[0, 0].tolist() == [1, 0]


def test_translation_exactly_at_threshold_end_to_end():
  cid = CLASSES.index("camera") + 1
  gt, pred = _rt(t=(0.0, 0.0, 1.0), scale=0.2), _rt(t=(0.05, 0.0, 1.0), scale=0.2)
  assert np.linalg.norm(pred[:3, 3] - gt[:3, 3]) * 100 == 5.0  # precondition: exactly 5 cm
  m = nm.compute_metrics(
    [_result([(cid, gt, (1, 1, 1))], [(cid, pred, (1, 1, 1), 1.0)])], CLASSES, **SMALL
  )
  k = CLASSES.index("camera")
  assert m.pose_ap_at(10, 5)[k] == 1.0 and m.pose_ap_at(10, 2)[k] == 0.0


def test_pose_is_gated_on_iou_matches():
  # Perfect rotation, 1 cm off, but a tiny box near the origin: IoU 0, so no pose match.
  cid = CLASSES.index("laptop") + 1
  gt, pred = _rt(t=(0.05, 0, 0)), _rt(t=(0.06, 0, 0), scale=0.01)
  res = _result([(cid, gt, (1, 1, 1))], [(cid, pred, (1, 1, 1), 1.0)])
  assert _oracle_iou(pred, gt, np.ones(3), np.ones(3), False) < 0.1
  k = CLASSES.index("laptop")
  gated = nm.compute_metrics([res], CLASSES, **SMALL)
  ungated = nm.compute_metrics([res], CLASSES, **SMALL, use_matches_for_pose=False)
  assert gated.num_pose_gt[k] == 0 and gated.pose_ap_at(5, 2)[k] == 0.0
  assert ungated.num_pose_gt[k] == 1 and ungated.pose_ap_at(5, 2)[k] == 1.0


# ------------------------------------------------------------------------------- AP and mean


def test_average_precision_hand_computed():
  # Ranked TP/FP: T F T T F, 4 GT. Monotone precision at recall .25, .5, .75: 1, .75, .75.
  scores = np.array([0.1, 0.9, 0.5, 0.8, 0.7])  # ranks: 1->0.9, 2->0.8, 3->0.7, 4->0.5, 5->0.1
  matched = np.array([False, True, True, False, True])  # by rank: T F T T F
  ap = nm.average_precision(matched, scores, 4)
  np.testing.assert_allclose(ap, 0.25 * 1 + 0.25 * 0.75 + 0.25 * 0.75, rtol=1e-12)
  assert nm.average_precision(np.zeros((3, 0), bool), np.zeros(0), 0).tolist() == [0, 0, 0]


def test_class_mean_is_unweighted():
  bottle, bowl = CLASSES.index("bottle") + 1, CLASSES.index("bowl") + 1
  g = [_rt(t=(x, 0, 1.0), scale=0.1) for x in (0.0, 0.5, 1.0)]
  gts = [(bottle, g[0], (1, 1, 1)), (bowl, g[1], (1, 1, 1)), (bowl, g[2], (1, 1, 1))]
  preds = [(bottle, g[0], (1, 1, 1), 0.9), (bowl, g[1], (1, 1, 1), 0.8)]
  with pytest.warns(UserWarning, match="no GT instance"):
    m = nm.compute_metrics([_result(gts, preds)], CLASSES, **SMALL)
  ap = m.iou_ap_at(0.5)
  assert ap[0] == 1.0 and ap[1] == 0.5 and np.isnan(ap[2])  # camera: no GT -> NaN
  assert ap[-1] == 0.75  # (1 + 0.5) / 2, not 2 / 3 weighted by instances
  assert nm.to_json(m)["metrics"]["IoU50"]["camera"] is None


# ------------------------------------------------------------------------ loop oracle, I/O


def _oracle_iou(rt1, rt2, s1, s2, sym, corrected=False):
  def corners(s):  # the reference get_3d_bbox layout, (3, 8)
    x, y, z = s[0] / 2, s[1] / 2, s[2] / 2
    return np.array([[x, y, z], [x, y, -z], [-x, y, z], [-x, y, -z],
                     [x, -y, z], [x, -y, -z], [-x, -y, z], [-x, -y, -z]]).T  # fmt: skip

  def one(r1):
    b1 = (r1 @ np.vstack([corners(s1), np.ones(8)]))[:3]
    b2 = (rt2 @ np.vstack([corners(s2), np.ones(8)]))[:3]
    ax = 1 if corrected else 0
    mx1, mn1, mx2, mn2 = b1.max(ax), b1.min(ax), b2.max(ax), b2.min(ax)
    ov = np.minimum(mx1, mx2) - np.maximum(mn1, mn2)
    inter = 0 if np.amin(ov) < 0 else np.prod(ov)
    with np.errstate(all="ignore"):
      return inter / (np.prod(mx1 - mn1) + np.prod(mx2 - mn2) - inter)

  if not sym:
    return one(rt1)
  best = 0
  for k in range(20):
    th = 2 * math.pi * k / 20.0
    ry = np.array(
      [
        [math.cos(th), 0, math.sin(th), 0],
        [0, 1, 0, 0],
        [-math.sin(th), 0, math.cos(th), 0],
        [0, 0, 0, 1],
      ]
    )
    best = max(best, one(rt1 @ ry))
  return best


def _oracle_errors(rt1, rt2, sym):
  r1 = rt1[:3, :3] / np.cbrt(np.linalg.det(rt1[:3, :3]))
  r2 = rt2[:3, :3] / np.cbrt(np.linalg.det(rt2[:3, :3]))
  if sym:
    y1, y2 = r1[:, 1], r2[:, 1]
    theta = np.arccos(np.clip(y1 @ y2 / (np.linalg.norm(y1) * np.linalg.norm(y2)), -1, 1))
  else:
    theta = np.arccos(np.clip((np.trace(r1 @ r2.T) - 1) / 2, -1, 1))
  return theta * 180 / np.pi, np.linalg.norm(rt1[:3, 3] - rt2[:3, 3]) * 100


def _oracle_ap(matched, scores, num_gt):
  order = np.argsort(scores, kind="stable")[::-1]
  matched = np.asarray(matched)[order]
  tp = np.cumsum(matched)
  prec = np.concatenate([[0], tp / (np.arange(len(tp)) + 1), [0]])
  rec = np.concatenate([[0], tp.astype(np.float32) / num_gt, [1]])
  for i in range(len(prec) - 2, -1, -1):
    prec[i] = max(prec[i], prec[i + 1])
  idx = np.where(rec[:-1] != rec[1:])[0] + 1
  return np.sum((rec[idx] - rec[idx - 1]) * prec[idx])


def _oracle_metrics(results, iou_thr, deg_thr, cm_thr):
  """Per-class (iou_ap [C, T], pose_ap [C, D, S]) by the reference's loops."""
  deg_thr, cm_thr = list(deg_thr) + [360], list(cm_thr) + [100]
  iou_out, pose_out = [], []
  for c, name in enumerate(CLASSES):
    iou_m, scores_all, pose_m, pscores, ngt, npgt = [[] for _ in iou_thr], [], [], [], 0, 0
    pose_m = [[[] for _ in cm_thr] for _ in deg_thr]
    for r in results:
      g = r["gt_class_ids"] == c + 1
      p = r["pred_class_ids"] == c + 1
      order = np.argsort(r["pred_scores"][p], kind="stable")[::-1]
      prt, psc, pss = (
        r["pred_RTs"][p][order],
        r["pred_scales"][p][order],
        r["pred_scores"][p][order],
      )
      grt, gsc, vis = r["gt_RTs"][g], r["gt_scales"][g], r["gt_handle_visibility"][g]
      sym = [name in NOCS.symmetric_names or (name == "mug" and v == 0) for v in vis]
      ov = np.zeros((len(prt), len(grt)), np.float32)
      for i in range(len(prt)):
        for j in range(len(grt)):
          ov[i, j] = _oracle_iou(prt[i], grt[j], psc[i], gsc[j], sym[j])
      matches = {}
      for thr in list(iou_thr) + [0.1]:
        gm, pm = -np.ones(len(grt)), -np.ones(len(prt))
        for i in range(len(prt)):
          for j in np.argsort(ov[i], kind="stable")[::-1]:
            if gm[j] > -1:
              continue
            if ov[i, j] < thr:
              break
            if ov[i, j] > thr:
              gm[j], pm[i] = i, j
              break
        matches[thr] = (gm, pm)
      for t, thr in enumerate(iou_thr):
        iou_m[t] += list(matches[thr][1] > -1)
      scores_all += list(pss)
      ngt += len(grt)
      gm, pm = matches[0.1]
      kp, kg = np.nonzero(pm > -1)[0], np.nonzero(gm > -1)[0]
      npgt += len(kg)
      pscores += list(pss[kp])
      err = np.array([[_oracle_errors(prt[i], grt[j], sym[j]) for j in kg] for i in kp]).reshape(
        len(kp), len(kg), 2
      )
      for d, dt in enumerate(deg_thr):
        for s, st in enumerate(cm_thr):
          gmatch, pmatch = -np.ones(len(kg)), -np.ones(len(kp))
          for i in range(len(kp)):
            for j in np.argsort(err[i].sum(-1), kind="stable"):
              if gmatch[j] > -1 or err[i, j, 0] > dt or err[i, j, 1] > st:
                continue
              gmatch[j], pmatch[i] = i, j
              break
          pose_m[d][s] += list(pmatch > -1)
    iou_out.append([_oracle_ap(iou_m[t], np.array(scores_all), ngt) for t in range(len(iou_thr))])
    pose_out.append(
      [
        [_oracle_ap(pose_m[d][s], np.array(pscores), npgt) for s in range(len(cm_thr))]
        for d in range(len(deg_thr))
      ]
    )
  return np.array(iou_out), np.array(pose_out)


def _random_results(rng, num_images):
  results = []
  for _ in range(num_images):
    gt, pred, vis = [], [], []
    for _ in range(rng.integers(2, 6)):
      cid = int(rng.integers(1, 7))
      rot, upper = np.linalg.qr(rng.normal(size=(3, 3)))
      rot = rot * np.sign(np.diag(upper))
      rot[:, 0] *= np.linalg.det(rot)  # a proper rotation, uniformly distributed
      t = rng.uniform([-0.3, -0.2, 0.6], [0.3, 0.2, 1.2])
      size = rng.uniform(0.3, 1.0, 3)
      size /= np.linalg.norm(size)
      s = rng.uniform(0.08, 0.3)
      gt.append((cid, _rt(rot, t, s), size))
      vis.append(int(rng.integers(0, 2)))
      for _ in range(rng.integers(0, 3)):  # noisy detections, sometimes mislabelled
        noise = _rot("y", rng.normal(0, 40)) @ _rot("x", rng.normal(0, 6))
        pcid = cid if rng.random() < 0.85 else int(rng.integers(1, 7))
        pt = t + rng.normal(0, 0.03, 3)
        psize = size * rng.uniform(0.8, 1.2, 3)
        pred.append((pcid, _rt(rot @ noise, pt, s * rng.uniform(0.85, 1.15)), psize, rng.random()))
    results.append(_result(gt, pred, vis))
  return results


def test_matches_loop_oracle_on_random_scenes():
  results = _random_results(np.random.default_rng(0), 25)
  iou_thr = (0.05, 0.1, 0.25, 0.5, 0.75)
  m = nm.compute_metrics(
    results,
    CLASSES,
    NOCS.symmetric_names,
    iou_thresholds=iou_thr,
    degree_thresholds=(5, 10, 20),
    shift_thresholds=(1, 2, 5),
  )
  iou_ap, pose_ap = _oracle_metrics(results, iou_thr, (5, 10, 20), (1, 2, 5))
  np.testing.assert_array_equal(m.iou_ap, iou_ap)
  np.testing.assert_array_equal(m.pose_ap, pose_ap)
  assert 0 < m.class_mean(m.iou_ap)[2] < 1 and 0 < m.pose_ap[:, 1, 1].mean() < 1  # non-trivial


def test_corrected_iou_pairs_match_oracle():
  results = _random_results(np.random.default_rng(1), 3)
  r = results[0]
  sym = np.array([True, False] * 5)[: len(r["gt_RTs"])]
  got = nm.pairwise_iou(
    r["pred_RTs"], r["pred_scales"], r["gt_RTs"], r["gt_scales"], sym, corrected=True
  )
  for i in range(got.shape[0]):
    for j in range(got.shape[1]):
      want = np.float32(
        _oracle_iou(
          r["pred_RTs"][i], r["gt_RTs"][j], r["pred_scales"][i], r["gt_scales"][j], sym[j], True
        )
      )
      assert got[i, j] == want


def test_empty_and_identity_predictions():
  # An image with GT but no prediction, and one with an identity-RT, unit-scale fallback.
  cid = CLASSES.index("bowl") + 1
  gt = [(cid, _rt(t=(0, 0, 1.0), scale=0.2), (1, 1, 1))]
  # VI-Net's no-pose marker [[I, 0], [0, 0, 0, 0]] (w = 0) is an unmatched prediction.
  unposed = np.eye(4)
  unposed[3, 3] = 0.0
  exact = (cid, gt[0][1], (1, 1, 1))
  results = [
    _result(gt, []),
    _result(gt, [(cid, np.eye(4), (1, 1, 1), 0.1)]),
    _result(gt, [exact + (0.5,), (cid, unposed, (1, 1, 1), 0.9)]),
    _result([], []),
  ]
  for pose_gate in (True, False):
    m = nm.compute_metrics(
      results, CLASSES, NOCS.symmetric_names, **SMALL, use_matches_for_pose=pose_gate
    )
    k = CLASSES.index("bowl")
    assert m.num_gt[k] == 3 and m.num_pred[k] == 3 and m.num_images == 4
    # Ranked: unposed (FP), exact (TP), identity (FP): recall 1/3 at precision 1/2.
    assert m.iou_ap_at(0.25)[k] == pytest.approx(1 / 6)
    assert m.pose_ap_at(5, 2)[k] == (1.0 if pose_gate else pytest.approx(1 / 6))


def test_bad_input_errors():
  good = _result([(1, _rt(), (1, 1, 1))], [(1, _rt(), (1, 1, 1), 1.0)])
  bad = dict(good, pred_RTs=np.zeros((1, 4, 4)))
  with pytest.raises(ValueError, match=r"results\[0\].*bottom rows"):
    nm.compute_metrics([bad], CLASSES)
  with pytest.raises(ValueError, match="not in 0..6"):
    nm.compute_metrics([dict(good, gt_class_ids=np.array([7]))], CLASSES)


def test_to_json_layout():
  results = _random_results(np.random.default_rng(2), 4)
  m = nm.compute_metrics(results, CLASSES, NOCS.symmetric_names, **SMALL)
  assert m.num_images == 4
  js = nm.to_json(m)
  for key in (
    "IoU25",
    "IoU50",
    "IoU75",
    "5deg2cm",
    "5deg5cm",
    "10deg2cm",
    "10deg5cm",
    "IoU50_corrected",
    "10cm",
  ):
    assert set(js["metrics"][key]) == set(CLASSES) | {"mean"}
  assert js["curves"]["rotation"]["thresholds"] == [5.0, 10.0]
  assert js["metrics"]["IoU50"]["mean"] == pytest.approx(100 * m.iou_ap_at(0.5)[-1])
