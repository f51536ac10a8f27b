"""NumPy reference procedures of the original code, written from the facts of
docs/reference.md: the oracles of the tests and the baselines that
the benchmarks race. Nothing here imports the library.
"""

from __future__ import annotations

import math

import ml_collections
import numpy as np


def centertrack_greedy(ct, tracking, det_bbox, det_cls, tr_ct, tr_bbox, tr_cls):
  """CenterTrack's Tracker.step distance, gates and greedy_assignment (docs/reference.md §7.2),
  float64.

  Squared distance between (ct + tracking) and the track ct, gated by both box areas and the
  class; rows in order take their argmin while it is < 1e16, and the column is set to 1e18.
  Returns the list of (detection, track) matches.
  """
  n, m = len(ct), len(tr_ct)
  if n == 0 or m == 0:
    return []
  dets = (ct + tracking).astype(np.float64)
  item_size = ((det_bbox[:, 2] - det_bbox[:, 0]) * (det_bbox[:, 3] - det_bbox[:, 1]))
  track_size = ((tr_bbox[:, 2] - tr_bbox[:, 0]) * (tr_bbox[:, 3] - tr_bbox[:, 1]))
  dist = (((tr_ct.reshape(1, -1, 2) - dets.reshape(-1, 1, 2)) ** 2).sum(axis=2))
  invalid = ((dist > track_size.reshape(1, m)) + (dist > item_size.reshape(n, 1))
             + (det_cls.reshape(n, 1) != tr_cls.reshape(1, m))) > 0
  dist = dist + invalid * 1e18
  matched = []
  for i in range(dist.shape[0]):
    j = dist[i].argmin()
    if dist[i][j] < 1e16:
      dist[:, j] = 1e18
      matched.append((i, j))
  return matched


# ============================================================================= CenterFusion
# Frustum association (docs/reference.md §3.1-3.4), object by object with NumPy slicing on CHW maps
# (negative slice starts included): the oracle for parity=True and parity=False.
def ref_alpha2rot_y(alpha, x, cx, fx):
  rot_y = alpha + np.arctan2(x - cx, fx)
  if rot_y > np.pi:
    rot_y -= 2 * np.pi
  if rot_y < -np.pi:
    rot_y += 2 * np.pi
  return rot_y


def ref_corner_z(dim, rot_y):
  c, s = np.cos(rot_y), np.sin(rot_y)
  r = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], np.float32)
  h, w, l = dim[0], dim[1], dim[2]
  x = [l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2]
  y = [0, 0, 0, 0, -h, -h, -h, -h]
  z = [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]
  return np.dot(r, np.array([x, y, z], np.float32))[2]


def ref_get_dist_thresh(calib, ct, dim, alpha):
  """CenterFusion's get_dist_thresh, the precedence bug included."""
  z = ref_corner_z(dim, ref_alpha2rot_y(alpha, ct[0], calib[0, 2], calib[0, 0]))
  return np.float32(max(z) - min(z) / 2.0)


def ref_half_depth(dim, rot_y):
  z = ref_corner_z(dim, rot_y)
  return np.float32((max(z) - min(z)) / 2.0)


def ref_pc_dep_to_hm(pc_hm, pc_dep, dep, bbox, dist_thresh, max_pc_dist, ratio=0.3):
  """pc_dep_to_hm on CHW maps (in place), exactly as docs/reference.md §3.1."""
  bbox = np.asarray(bbox, np.float32)
  ct = np.array([(bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2], np.float32)
  bi = np.array([np.floor(bbox[0]), np.floor(bbox[1]), np.ceil(bbox[2]), np.ceil(bbox[3])],
                np.int32)
  roi = pc_dep[:, bi[1]:bi[3] + 1, bi[0]:bi[2] + 1]
  d, vx, vz = roi[0], roi[1], roi[2]
  nz = np.nonzero(d)
  if len(nz[0]) == 0:
    return
  nd, nvx, nvz = d[nz], vx[nz], vz[nz]
  within = (nd < dep + dist_thresh) & (nd > max(0, dep - dist_thresh))
  match_d, match_vx, match_vz = nd[within], nvx[within], nvz[within]
  if len(match_d) == 0:
    return
  j = np.argmin(match_d)
  dist = match_d[j] / max_pc_dist
  w = bbox[2] - bbox[0]
  w_interval = ratio * w
  w_min, w_max = int(ct[0] - w_interval / 2.), int(ct[0] + w_interval / 2.)
  h = bbox[3] - bbox[1]
  h_interval = ratio * h
  h_min, h_max = int(ct[1] - h_interval / 2.), int(ct[1] + h_interval / 2.)
  pc_hm[0, h_min:h_max + 1, w_min:w_max + 1 + 1] = dist
  pc_hm[1, h_min:h_max + 1, w_min:w_max + 1 + 1] = match_vx[j]
  pc_hm[2, h_min:h_max + 1, w_min:w_max + 1 + 1] = match_vz[j]


def ref_gt_pc_hm(pc_dep_hwc, boxes, calib, trans_output, max_pc_dist, parity):
  """docs/reference.md §3.3: GT boxes in annotation order, output-space clipped boxes.
  Returns HWC."""
  pc_dep = np.ascontiguousarray(np.asarray(pc_dep_hwc).transpose(2, 0, 1))
  out_h, out_w = pc_dep.shape[1:]
  pc_hm = np.zeros_like(pc_dep)
  for o in range(len(boxes['mask'])):
    if not boxes['mask'][o]:
      continue
    x1, y1, x2, y2 = boxes['bbox'][o]
    rect = np.array([[x1, y1], [x1, y2], [x2, y2], [x2, y1]], np.float32)
    rect = rect @ trans_output[:, :2].T + trans_output[:, 2]
    bbox = np.concatenate([rect.min(0), rect.max(0)]).astype(np.float32)
    bbox[[0, 2]] = np.clip(bbox[[0, 2]], 0, out_w - 1)
    bbox[[1, 3]] = np.clip(bbox[[1, 3]], 0, out_h - 1)
    if bbox[3] - bbox[1] <= 0 or bbox[2] - bbox[0] <= 0:
      continue
    ct = np.array([(bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2], np.float32)
    if parity:
      thr = ref_get_dist_thresh(calib, ct, boxes['dim'][o], boxes['alpha'][o])
    else:
      thr = ref_half_depth(boxes['dim'][o], boxes['rot_y'][o])
    ref_pc_dep_to_hm(pc_hm, pc_dep, boxes['depth'][o], bbox, thr, max_pc_dist)
  return pc_hm.transpose(1, 2, 0)


def ref_get_alpha(rot):
  if rot[1] > rot[5]:
    return math.atan2(rot[2], rot[3]) - 0.5 * np.pi
  return math.atan2(rot[6], rot[7]) + 0.5 * np.pi


def ref_sigmoid(x):
  return np.float32(1) / (np.float32(1) + np.exp(-x))


def ref_pred_pc_hm(pc_dep_hwc, outputs, calib, trans_output, k, max_pc_dist, parity):
  """docs/reference.md §3.4 generate_pc_hm (parity) or the paper's procedure; outputs are HWC.
  Returns HWC."""
  pc_dep = np.ascontiguousarray(np.asarray(pc_dep_hwc).transpose(2, 0, 1))
  out_h, out_w = pc_dep.shape[1:]
  hm = np.asarray(outputs['hm']).transpose(2, 0, 1)   # C,H,W
  if parity:
    scores = hm
  else:
    heat = ref_sigmoid(hm)
    padded = np.pad(heat, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    hmax = np.max([padded[:, i:i + out_h, j:j + out_w] for i in range(3) for j in range(3)], 0)
    scores = heat * (hmax == heat)
  flat = scores.reshape(-1)
  order = np.argsort(-flat, kind='stable')[:k]
  inv = np.linalg.inv(np.vstack([trans_output, [0, 0, 1]]))
  pc_hm = np.zeros_like(pc_dep)
  for ind in order:
    pix = ind % (out_h * out_w)
    y0, x0 = pix // out_w, pix % out_w
    get = lambda name: np.asarray(outputs[name])[y0, x0]
    if parity:
      xs, ys = np.float32(x0 + 0.5), np.float32(y0 + 0.5)
    else:
      xs, ys = np.float32(x0) + get('reg')[0], np.float32(y0) + get('reg')[1]
    dep = np.float32(1) / (ref_sigmoid(get('dep')[0]) + np.float32(1e-6)) - np.float32(1)
    wh = np.maximum(get('wh'), 0)
    bbox = np.array([xs - wh[0] / 2, ys - wh[1] / 2, xs + wh[0] / 2, ys + wh[1] / 2], np.float32)
    alpha = ref_get_alpha(get('rot'))
    if parity:
      ct = np.array([(bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2], np.float32)
      thr = ref_get_dist_thresh(calib, ct, get('dim'), alpha)
    else:
      bbox[[0, 2]] = np.clip(bbox[[0, 2]], 0, out_w - 1)
      bbox[[1, 3]] = np.clip(bbox[[1, 3]], 0, out_h - 1)
      if bbox[3] - bbox[1] <= 0 or bbox[2] - bbox[0] <= 0:
        continue
      ct = np.array([(bbox[0] + bbox[2]) / 2, (bbox[1] + bbox[3]) / 2], np.float32)
      ct_full = inv[:2, :2] @ ct + inv[:2, 2]
      thr = ref_half_depth(get('dim'), ref_alpha2rot_y(alpha, ct_full[0], calib[0, 2],
                                                        calib[0, 0]))
    ref_pc_dep_to_hm(pc_hm, pc_dep, dep, bbox, thr, max_pc_dist)
  return pc_hm.transpose(1, 2, 0)


# ----------------------------------------------------------------------------- random inputs
H, W, FULL_W, FULL_H = 112, 200, 1600, 900
CALIB = np.array([[1266.4, 0, 816.3, 0], [0, 1266.4, 491.5, 0], [0, 0, 1, 0]], np.float32)
TRANS_OUT = np.array([[0.125, 0, 0], [0, 0.125, -0.25]], np.float32)   # 1600x900 -> 200x112


def random_pc_dep(rng, n_pillars=150):
  """A pillar-like map: rectangles of constant (depth, vx, vz), far ones painted first."""
  pc = np.zeros((3, H, W), np.float32)
  depth = np.sort(rng.uniform(1, 60, n_pillars))[::-1].astype(np.float32)
  for d in depth:
    u, v = rng.uniform(0, W), rng.uniform(10, H)
    hh, ww = 160 / d * 1.5, max(1.0, 160 / d * 0.2)
    r0, c0 = int(round(max(v - hh, 0))), int(round(max(u - ww / 2, 0)))
    r1, c1 = int(round(v)), int(round(min(u + ww / 2, W)))
    pc[:, r0:r1, c0:c1] = np.array([d, rng.normal(0, 5), rng.normal(0, 5)], np.float32)[:, None,
                                                                                          None]
  # A few isolated ties: equal depths with different velocities.
  pc[:, 50, 20:24] = np.array([30.0, 1.0, 2.0], np.float32)[:, None]
  pc[:, 52, 20:24] = np.array([30.0, -1.0, -2.0], np.float32)[:, None]
  return pc.transpose(1, 2, 0)


def random_outputs(rng, pc_dep, c=10):
  """Primary-head outputs: wide boxes (many cross the map edges), depths near radar."""
  nz = pc_dep[..., 0][pc_dep[..., 0] > 0]
  target = rng.choice(nz, (H, W)) + rng.normal(0, 1.0, (H, W))
  dep_logit = -np.log(np.clip(target, 0.5, None))   # sigmoid^-1(1 / (1 + d))
  return {
      'hm': rng.normal(0, 1, (H, W, c)).astype(np.float32),
      'wh': rng.normal(20, 25, (H, W, 2)).astype(np.float32),
      'reg': rng.uniform(0, 1, (H, W, 2)).astype(np.float32),
      'dep': dep_logit[..., None].astype(np.float32),
      'dim': np.stack([rng.uniform(1, 3, (H, W)), rng.uniform(0.5, 3, (H, W)),
                       rng.uniform(0.5, 10, (H, W))], -1).astype(np.float32),
      'rot': rng.normal(0, 1, (H, W, 8)).astype(np.float32),
  }


def make_config(parity: bool, k: int = 100):
  c = ml_collections.ConfigDict()
  c.fusion = dict(parity=parity, hm_to_box_ratio=0.3, frustum_expansion=0.0,
                  normalize_depth=True)
  c.data = dict(max_pc_dist=60.0)
  c.decode = dict(K=k)
  return ml_collections.ConfigDict(c)
