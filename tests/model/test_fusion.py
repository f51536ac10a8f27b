"""Frustum fusion against a per-object NumPy loop of the reference procedure
(docs/reference.md §3.1-3.4).

The reference functions (benchmarks/reference.py) are written from docs/reference.md, object by
object with NumPy slicing on CHW maps (negative slice starts included), and serve as the independent
oracle for both `parity=True` (CenterFusion exactly) and `parity=False` (the paper's procedure).
They are also the baseline of benchmarks/model.py.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.reference import CALIB
from benchmarks.reference import FULL_H
from benchmarks.reference import FULL_W
from benchmarks.reference import H
from benchmarks.reference import make_config
from benchmarks.reference import random_outputs
from benchmarks.reference import random_pc_dep
from benchmarks.reference import ref_gt_pc_hm
from benchmarks.reference import ref_pred_pc_hm
from benchmarks.reference import TRANS_OUT
from benchmarks.reference import W
from cftrack_jax.core import types
from cftrack_jax.model import fusion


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
