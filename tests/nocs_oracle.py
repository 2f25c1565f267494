"""Shared by the NOCS-protocol tests: result-dict builders and a loop oracle of the reference.

The oracle (`oracle_*`) transcribes the reference NOCS / VI-Net evaluation one pair and one
prediction at a time in plain Python loops; the vectorised `sphere_jax.eval` modules must agree
with it exactly.
"""

import math

import numpy as np

from sphere_jax.eval import nocs_metrics as nm

NOCS = nm.PROTOCOLS["nocs"]
CLASSES = NOCS.class_names  # bottle bowl camera can laptop mug

SMALL = dict(
  iou_thresholds=(0.1, 0.25, 0.5, 0.75), degree_thresholds=(5, 10), shift_thresholds=(2, 5, 10)
)


def rt(rotation=None, t=(0.0, 0.0, 1.0), scale=1.0):
  rt = np.eye(4)
  rt[:3, :3] = scale * (np.eye(3) if rotation is None else rotation)
  rt[:3, 3] = t
  return rt


def rot(axis, degrees):
  c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
  if axis == "x":
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
  if axis == "y":
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def make_result(gt, pred, visibility=None):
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


def oracle_iou(rt1, rt2, s1, s2, sym, corrected=False):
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


def oracle_errors(rt1, rt2, sym):
  r1 = rt1[:3, :3] / np.cbrt(np.linalg.det(rt1[:3, :3]))
  r2 = rt2[:3, :3] / np.cbrt(np.linalg.det(rt2[:3, :3]))
  if sym:
    y1, y2 = r1[:, 1], r2[:, 1]
    theta = np.arccos(np.clip(y1 @ y2 / (np.linalg.norm(y1) * np.linalg.norm(y2)), -1, 1))
  else:
    theta = np.arccos(np.clip((np.trace(r1 @ r2.T) - 1) / 2, -1, 1))
  return theta * 180 / np.pi, np.linalg.norm(rt1[:3, 3] - rt2[:3, 3]) * 100


def oracle_ap(matched, scores, num_gt):
  order = np.argsort(scores, kind="stable")[::-1]
  matched = np.asarray(matched)[order]
  tp = np.cumsum(matched)
  prec = np.concatenate([[0], tp / (np.arange(len(tp)) + 1), [0]])
  rec = np.concatenate([[0], tp.astype(np.float32) / num_gt, [1]])
  for i in range(len(prec) - 2, -1, -1):
    prec[i] = max(prec[i], prec[i + 1])
  idx = np.where(rec[:-1] != rec[1:])[0] + 1
  return np.sum((rec[idx] - rec[idx - 1]) * prec[idx])


def oracle_metrics(results, iou_thr, deg_thr, cm_thr):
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
          ov[i, j] = oracle_iou(prt[i], grt[j], psc[i], gsc[j], sym[j])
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
      err = np.array([[oracle_errors(prt[i], grt[j], sym[j]) for j in kg] for i in kp]).reshape(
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
    iou_out.append([oracle_ap(iou_m[t], np.array(scores_all), ngt) for t in range(len(iou_thr))])
    pose_out.append(
      [
        [oracle_ap(pose_m[d][s], np.array(pscores), npgt) for s in range(len(cm_thr))]
        for d in range(len(deg_thr))
      ]
    )
  return np.array(iou_out), np.array(pose_out)


def random_results(rng, num_images):
  results = []
  for _ in range(num_images):
    gt, pred, vis = [], [], []
    for _ in range(rng.integers(2, 6)):
      cid = int(rng.integers(1, 7))
      q, upper = np.linalg.qr(rng.normal(size=(3, 3)))
      q = q * np.sign(np.diag(upper))
      q[:, 0] *= np.linalg.det(q)  # a proper rotation, uniformly distributed
      t = rng.uniform([-0.3, -0.2, 0.6], [0.3, 0.2, 1.2])
      size = rng.uniform(0.3, 1.0, 3)
      size /= np.linalg.norm(size)
      s = rng.uniform(0.08, 0.3)
      gt.append((cid, rt(q, t, s), size))
      vis.append(int(rng.integers(0, 2)))
      for _ in range(rng.integers(0, 3)):  # noisy detections, sometimes mislabelled
        noise = rot("y", rng.normal(0, 40)) @ rot("x", rng.normal(0, 6))
        pcid = cid if rng.random() < 0.85 else int(rng.integers(1, 7))
        pt = t + rng.normal(0, 0.03, 3)
        psize = size * rng.uniform(0.8, 1.2, 3)
        pred.append((pcid, rt(q @ noise, pt, s * rng.uniform(0.85, 1.15)), psize, rng.random()))
    results.append(make_result(gt, pred, vis))
  return results
