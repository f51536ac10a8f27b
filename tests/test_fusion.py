"""Frustum fusion against a per-object NumPy loop of the reference procedure (digest §3.1-3.4).

The reference functions below are written from the digest, object by object with NumPy slicing
on CHW maps (negative slice starts included), and serve as the independent oracle for both
`parity=True` (CenterFusion exactly) and `parity=False` (the paper's procedure). They are also
the baseline of eval/bench_model.py.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from cftrack_jax import types
from cftrack_jax.model import fusion


# ----------------------------------------------------------------------------- the oracle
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
  """pc_dep_to_hm on CHW maps (in place), exactly as the digest's §3.1."""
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
  """§3.3: GT boxes in annotation order, output-space clipped boxes. Returns HWC."""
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
  """§3.4 generate_pc_hm (parity) or the paper's procedure; outputs are HWC. Returns HWC."""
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


def random_boxes(rng, o, pc_dep):
  """GT-like objects in full-res; depth taken near a radar pixel so that many match."""
  w = rng.uniform(8, 500, o)
  h = rng.uniform(8, 400, o)
  x1 = rng.uniform(-200, FULL_W, o)
  y1 = rng.uniform(-100, FULL_H, o)
  bbox = np.stack([x1, y1, np.minimum(x1 + w, FULL_W - 1), np.minimum(y1 + h, FULL_H - 1)], -1)
  bbox = np.clip(bbox, 0, [FULL_W - 1, FULL_H - 1, FULL_W - 1, FULL_H - 1]).astype(np.float32)
  nz = pc_dep[..., 0][pc_dep[..., 0] > 0]
  depth = (rng.choice(nz, o) + rng.normal(0, 1.5, o)).astype(np.float32)
  dim = np.stack([rng.uniform(1, 3, o), rng.uniform(0.5, 3, o), rng.uniform(0.5, 10, o)],
                 -1).astype(np.float32)
  rot_y = rng.uniform(-np.pi, np.pi, o).astype(np.float32)
  alpha = rng.uniform(-np.pi, np.pi, o).astype(np.float32)
  mask = rng.random(o) < 0.9
  return dict(bbox=bbox, depth=depth, dim=dim, rot_y=rot_y, alpha=alpha, mask=mask)


def to_boxes(b):
  o = len(b['mask'])
  z = lambda *s: jnp.zeros(s, jnp.float32)
  return types.Boxes(
      bbox=jnp.asarray(b['bbox']), center=z(o, 2), location=z(o, 3), depth=jnp.asarray(b['depth']),
      dim=jnp.asarray(b['dim']), rot_y=jnp.asarray(b['rot_y']), alpha=jnp.asarray(b['alpha']),
      velocity=z(o, 3), velocity_mask=jnp.zeros((o,), bool), cls=jnp.zeros((o,), jnp.int32),
      attribute=jnp.full((o,), -1, jnp.int32), track_id=jnp.zeros((o,), jnp.int32),
      mask=jnp.asarray(b['mask']))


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


# ----------------------------------------------------------------------------- tests
def test_python_slice_matches_numpy():
  n = 7
  starts, stops = np.meshgrid(np.arange(-10, 11), np.arange(-10, 11))
  lo, hi = fusion.python_slice(jnp.asarray(starts), jnp.asarray(stops), n)
  for s, e, l, h in zip(starts.ravel(), stops.ravel(), np.asarray(lo).ravel(),
                        np.asarray(hi).ravel()):
    assert list(range(n))[s:e] == list(range(l, h)), (s, e)


def test_last_writer_matches_loop():
  rng = np.random.default_rng(1)
  k = 100   # 4 bitset words, the last one partial
  rect = np.stack([rng.integers(0, 20, k), rng.integers(0, 25, k), rng.integers(0, 30, k),
                   rng.integers(0, 35, k)], -1).astype(np.int32)
  active = rng.random(k) < 0.8
  want = np.full((20, 30), -1)
  for j in range(k):
    if active[j]:
      want[rect[j, 0]:rect[j, 1], rect[j, 2]:rect[j, 3]] = j
  got = jax.jit(lambda r, a: fusion.last_writer(r, a, (20, 30)))(rect, active)
  np.testing.assert_array_equal(np.asarray(got), want)


def test_dist_thresh_precedence_bug():
  dim = jnp.array([[1.5, 2.0, 4.0]])
  rot = jnp.array([0.3])
  a = (abs(math.sin(0.3)) * 4.0 + abs(math.cos(0.3)) * 2.0) / 2
  np.testing.assert_allclose(fusion.dist_thresh(dim, rot, parity=False), [a], rtol=1e-6)
  np.testing.assert_allclose(fusion.dist_thresh(dim, rot, parity=True), [1.5 * a], rtol=1e-6)


@pytest.fixture(scope='module')
def frames():
  rng = np.random.default_rng(0)
  pcs = [random_pc_dep(rng) for _ in range(3)]
  return rng, pcs


@pytest.fixture(scope='module')
def gt_fns():
  return {p: jax.jit(lambda *a, p=p: fusion.fusion_pc_hm(*a[:3], make_config(p), boxes=a[3]))
          for p in (True, False)}


def check_gt_fusion(fn, pcs, boxes, parity):
  """fusion_pc_hm on GT boxes == the reference loop, frame by frame; returns painted pixels [B]."""
  batched = jax.tree.map(lambda *x: jnp.stack(x), *[to_boxes(b) for b in boxes])
  b = len(pcs)
  got = fn(jnp.asarray(np.stack(pcs)), jnp.asarray(np.stack([CALIB] * b)),
           jnp.asarray(np.stack([TRANS_OUT] * b)), batched)
  painted = []
  for i in range(b):
    want = ref_gt_pc_hm(pcs[i], boxes[i], CALIB, TRANS_OUT, 60.0, parity)
    np.testing.assert_array_equal(np.asarray(got[i]), want)
    painted.append((want[..., 0] > 0).sum())
  return np.array(painted)


@pytest.mark.parametrize('parity', [True, False])
def test_gt_fusion_identical_to_reference(frames, gt_fns, parity):
  rng, pcs = frames
  boxes = [random_boxes(rng, 64, pc) for pc in pcs]
  assert check_gt_fusion(gt_fns[parity], pcs, boxes, parity).sum() > 500   # real matches


def test_gt_fusion_extreme_maps(gt_fns):
  """No radar at all, a pixel-wise random map (~22k runs: many loop steps, ties), and full-height
  columns, in one batch (the loop runs for the densest frame)."""
  rng = np.random.default_rng(5)
  dense = np.stack([np.round(rng.uniform(1, 40, (H, W)) * 2) / 2, rng.normal(0, 5, (H, W)),
                    rng.normal(0, 5, (H, W))], -1).astype(np.float32)
  columns = np.tile(np.stack([rng.choice([0.0, 10.0, 20.0], W), rng.normal(0, 5, W),
                              rng.normal(0, 5, W)], -1)[None].astype(np.float32), (H, 1, 1))
  empty = np.zeros((H, W, 3), np.float32)
  empty_boxes = np.ones((H, W, 3), np.float32)   # random_boxes draws depths from a map
  boxes = [random_boxes(rng, 64, pc) for pc in (dense, columns, empty_boxes)]
  painted = check_gt_fusion(gt_fns[False], [dense, columns, empty], boxes, False)
  assert (painted[:2] > 100).all() and painted[2] == 0


@pytest.mark.parametrize('parity', [True, False])
def test_pred_fusion_identical_to_reference(frames, parity):
  rng, pcs = frames
  outs = [random_outputs(rng, pc) for pc in pcs]
  b = len(pcs)
  batched = {k: jnp.asarray(np.stack([o[k] for o in outs])) for k in outs[0]}
  got = jax.jit(lambda *a: fusion.fusion_pc_hm(*a[:3], make_config(parity), outputs=a[3]))(
      jnp.asarray(np.stack(pcs)), jnp.asarray(np.stack([CALIB] * b)),
      jnp.asarray(np.stack([TRANS_OUT] * b)), batched)
  painted = 0
  for i in range(b):
    want = ref_pred_pc_hm(pcs[i], outs[i], CALIB, TRANS_OUT, 100, 60.0, parity)
    np.testing.assert_array_equal(np.asarray(got[i]), want)
    painted += (want[..., 0] > 0).sum()
  assert painted > 500


def ref_closest(depth, roi, lo, hi):
  """Row-major scan of each ROI: the flat index of the first minimum depth in (lo, hi), or -1."""
  w = depth.shape[1]
  out = []
  for (r0, r1, c0, c1), l, h in zip(roi, lo, hi):
    win = depth[r0:r1, c0:c1]
    ok = (win != 0) & (win > l) & (win < h)
    if not ok.any():
      out.append(-1)
      continue
    y, x = np.unravel_index(np.argmin(np.where(ok, win, np.inf)), win.shape)
    out.append((r0 + y) * w + c0 + x)
  return np.array(out)


def test_vertical_runs_match_loop():
  rng = np.random.default_rng(4)
  depth = random_pc_dep(rng)[..., 0]
  starts, changes, total = jax.jit(fusion.vertical_runs)(jnp.asarray(depth))
  runs = []
  for x in range(W):
    for y in range(H):
      if depth[y, x] != 0 and (y == 0 or depth[y, x] != depth[y - 1, x]):
        end = y + 1
        while end < H and depth[end, x] == depth[y, x]:
          end += 1
        runs.append((x, y, end, depth[y, x]))
  assert int(total[-1]) == len(runs) > 100
  got = jax.jit(lambda d: fusion._runs_slice(d, fusion.vertical_runs(d), 0, len(runs) + 5))(
      jnp.asarray(depth))
  got = np.stack([np.asarray(g, np.float64) for g in got], -1)
  np.testing.assert_array_equal(got[:len(runs)], np.array(runs, np.float64))
  assert (got[len(runs):, 3] == 0).all()   # past the last run: depth 0, never a match


@pytest.fixture(scope='module')
def closest_fns():
  blocks = (8, fusion.RUN_BLOCK)
  return {b: jax.jit(lambda *a, b=b: fusion.closest_in_frustum(*a, block=b)) for b in blocks}


@pytest.mark.parametrize('kind', ['pillars', 'empty', 'single', 'dense', 'columns'])
def test_closest_matches_scan(closest_fns, kind):
  """Any number of runs (several loop steps: block 8, or a dense map), ties, and
  empty or clipped ROIs give the row-major scan's pixel."""
  rng = np.random.default_rng(3)
  depth = {
      'pillars': lambda: random_pc_dep(rng)[..., 0],
      'empty': lambda: np.zeros((H, W), np.float32),
      'single': lambda: np.pad(np.full((1, 1), 20.0, np.float32), ((60, H - 61), (90, W - 91))),
      # Every pixel its own run, half-metre depths: many ties across rows and columns.
      'dense': lambda: (np.round(rng.uniform(1, 40, (H, W)) * 2) / 2).astype(np.float32),
      # Full-height runs: every ROI cuts them, so ties resolve on the ROI's top row.
      'columns': lambda: np.tile(rng.choice([0.0, 10.0, 20.0], W).astype(np.float32), (H, 1)),
  }[kind]()
  k = 100
  r0, c0 = rng.integers(-5, H, k), rng.integers(-5, W, k)
  roi = np.stack([r0, r0 + rng.integers(0, 100, k), c0, c0 + rng.integers(0, 190, k)], -1)
  roi = np.clip(roi, 0, [H, H, W, W]).astype(np.int32)
  roi[:5, 1] = roi[:5, 0]   # empty row ranges
  lo = rng.uniform(0, 30, k).astype(np.float32)
  hi = lo + rng.uniform(0, 15, k).astype(np.float32)
  lo[-10:], hi[-10:] = 0, 100   # wide windows
  want = ref_closest(depth, roi, lo, hi)
  for fn in closest_fns.values():
    got = fn(jnp.asarray(depth), jnp.asarray(roi), jnp.asarray(lo), jnp.asarray(hi))
    np.testing.assert_array_equal(np.asarray(got), want)
  if kind in ('pillars', 'dense', 'columns'):
    assert (want >= 0).sum() > 20
